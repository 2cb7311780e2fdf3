"""The pages work under their Content-Security-Policy (no inline script, handler or style is
blocked), and the policy is enforced: a script injected inline does not run."""


import pytest

from tests.browser.chromium import VIEWPORTS
from trainer.queries import seed_queries

# every CSP violation of the page, as the browser reports it to the page itself
WATCH = """
window.__violations = [];
document.addEventListener("securitypolicyviolation",
  (e) => window.__violations.push(`${e.violatedDirective} blocked ${e.blockedURI || "inline"}`));
"""




@pytest.mark.slow
def test_the_pages_work_under_their_content_security_policy(service, browser):
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    with LiveServer(service.app) as live:
        page = browser.new_page(viewport=VIEWPORTS["desktop"])
        page.add_init_script(WATCH)
        console = []
        page.on("console", lambda m: console.append(m.text) if "Content Security Policy" in m.text else None)
        # the labelling page: consent, demographics skipped, one answer (the images are fetched from the API)
        page.goto(f"{live.url}/e/rooms?PROLIFIC_PID=P1")
        page.get_by_role("button", name="I agree, start").click()
        page.get_by_role("button", name="Skip").click()
        page.locator("#screen-label").wait_for(state="visible")
        page.wait_for_function("() => ['goal', 'left', 'right'].every(w => document.getElementById(`img-${w}`).naturalWidth > 0)")
        page.locator("#app[data-state=ready]").wait_for()
        page.locator("button.answer.left").click()
        page.wait_for_function("() => document.getElementById('progress').textContent.startsWith('1 /')")
        labelling = page.evaluate("window.__violations")
        # the admin login and the dashboard, whose script draws the charts
        page.goto(f"{live.url}/admin")
        page.fill("input[name=token]", service.settings.admin_token)
        page.get_by_role("button", name="Log in").click()
        page.wait_for_function("() => document.getElementById('labels-total')?.textContent === '1'")
        dashboard = page.evaluate("window.__violations")
        assert (labelling, dashboard, console) == ([], [], [])
        # and the policy holds: an inline script does not run, and the browser says why
        ran = page.evaluate("""() => { const s = document.createElement("script");
            s.textContent = "window.__ran = true"; document.body.appendChild(s); return window.__ran === true; }""")
        assert not ran
        page.wait_for_function("() => window.__violations.length > 0")
        assert page.evaluate("window.__violations")[0].startswith("script-src")
        page.close()
