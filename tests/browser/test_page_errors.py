"""The labelling page says what went wrong, in plain words, and tries again where that helps: a
refusal (403, as from a misconfigured proxy), too many requests (429 with Retry-After), a server
that cannot be reached (the connection fails, or a 502 from a proxy) and a session that cannot be
started again (401). Requests are answered or broken by Playwright's route interception, a few
times, then let through to the real server.

Screenshots are kept in test-artifacts/browser/errors-*.png (look at them)."""

import pytest
from sqlalchemy import select

from server.models import Annotator, Label
from tests.browser.chromium import ARTIFACTS, VIEWPORTS
from trainer.queries import seed_queries

READY = "#app[data-state=ready]"
NEXT = "**/api/v1/experiments/rooms/queries/next"
# every text the message area shows, in order (a wait for a one-second countdown step could miss it)
RECORD = """
window.__notices = [];
document.addEventListener("DOMContentLoaded", () => {
  const el = document.getElementById("notice");
  new MutationObserver(() => { if (el.textContent) window.__notices.push(el.textContent); })
    .observe(el, { childList: true, characterData: true, subtree: true });
});
"""


def broken(times: int, fail):
    """A route handler that calls ``fail(route)`` for the first ``times`` requests, then lets them through."""
    calls = {"failed": 0}

    def handle(route):
        if calls["failed"] < times:
            calls["failed"] += 1
            return fail(route)
        return route.continue_()

    handle.calls = calls
    return handle


def open_page(browser, live, device):  # noqa: F811
    page = browser.new_page(viewport=VIEWPORTS[device], is_mobile=device == "phone")
    page.add_init_script(RECORD)
    page.goto(f"{live.url}/e/rooms")
    return page


def notice(page):
    return page.locator("#notice-box [role=status]")


def shot(page, name):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"errors-{name}.png"), full_page=True)


@pytest.mark.slow
@pytest.mark.parametrize("device", ["phone", "desktop"])
def test_a_refused_continue_on_the_demographics_form_says_so_and_try_again_goes_on(service, browser, device):  # noqa: F811
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    with LiveServer(service.app) as live:
        page = open_page(browser, live, device)
        refuse = broken(1, lambda route: route.fulfill(status=403, json={"detail": "cross-site request refused"}))
        page.route("**/api/v1/annotators/me/demographics", refuse)
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#screen-demographics").wait_for(state="visible")
        page.select_option("select[name=country]", "Spain")
        page.get_by_role("button", name="Continue").click()
        notice(page).get_by_text("The server refused this request").wait_for()
        assert notice(page).get_attribute("aria-live") == "polite"
        assert "please tell the study's organiser" in notice(page).text_content()
        assert "cross-site request refused" in notice(page).text_content()  # the server's reason, for the organiser
        assert page.locator("#notice-box").is_visible() and page.locator("#screen-demographics").is_visible()
        assert page.locator("#screen-label").is_hidden()
        shot(page, f"{device}-403-demographics")
        page.get_by_role("button", name="Try again").click()
        page.locator(READY).wait_for()
        assert notice(page).text_content() == "" and page.get_by_role("button", name="Try again").is_hidden()
        shot(page, f"{device}-403-recovered")
        page.close()
    with service.app.state.sessions() as session:
        assert list(session.scalars(select(Annotator.country))) == ["Spain"]
    assert refuse.calls["failed"] == 1


@pytest.mark.slow
def test_too_many_requests_waits_what_retry_after_says_then_labels_on(service, browser):  # noqa: F811
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    with LiveServer(service.app) as live:
        page = open_page(browser, live, "phone")
        limit = broken(2, lambda route: route.fulfill(status=429, headers={"Retry-After": "1"},
                                                      json={"detail": "too many requests from this annotator"}))
        page.route(NEXT, limit)
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#demographics-skip").click()
        notice(page).get_by_text("Too many requests, waiting 1 s").wait_for()
        shot(page, "phone-429")
        page.locator(READY).wait_for()  # tried again by itself, twice
        assert limit.calls["failed"] == 2 and notice(page).text_content() == ""
        assert page.evaluate("window.__notices") == ["Too many requests, waiting 1 s before trying again."] * 2

        # an answer that is refused for being too fast is sent again after the wait, and stored once
        page.route("**/api/v1/queries/*/label", broken(1, lambda route: route.fulfill(
            status=429, headers={"Retry-After": "1"}, json={"detail": "slow down"})))
        page.keyboard.press("ArrowLeft")
        notice(page).get_by_text("Too many requests").wait_for()
        page.locator("#progress", has_text="1 / ").wait_for()
        page.close()
    with service.app.state.sessions() as session:
        assert list(session.scalars(select(Label.choice))) == ["left"]


@pytest.mark.slow
@pytest.mark.parametrize("failure", ["connection", "502"])
def test_an_unreachable_server_is_retried_with_backoff_until_it_answers(service, browser, failure):  # noqa: F811
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    fail = ((lambda route: route.abort("connectionrefused")) if failure == "connection"
            else (lambda route: route.fulfill(status=502, content_type="text/html", body="<h1>Bad Gateway</h1>")))
    with LiveServer(service.app) as live:
        page = open_page(browser, live, "desktop")
        down = broken(2, fail)  # waits 1 s, then 2 s
        page.route(NEXT, down)
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#demographics-skip").click()
        notice(page).get_by_text("Cannot reach the server").wait_for()
        shot(page, f"desktop-unreachable-{failure}")
        page.locator(READY).wait_for()
        assert down.calls["failed"] == 2 and notice(page).text_content() == ""
        why = " (it answered 502)" if failure == "502" else ""
        assert page.evaluate("window.__notices") == [  # waits of 1 s, then 2 s
            f"Cannot reach the server{why}, retrying in {n} s." for n in (1, 2)]
        page.keyboard.press("ArrowRight")
        page.locator("#progress", has_text="1 / ").wait_for()
        page.close()
    with service.app.state.sessions() as session:
        assert list(session.scalars(select(Label.choice))) == ["right"]


@pytest.mark.slow
def test_a_session_that_cannot_be_started_says_so_with_a_reload_button(service, browser):  # noqa: F811
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=1)
    with LiveServer(service.app) as live:
        page = open_page(browser, live, "phone")
        page.route("**/api/v1/annotators", lambda route: route.fulfill(status=400, json={"detail": "bad request"}))
        page.get_by_role("button", name="I agree, start").click()
        notice(page).get_by_text("Your session with the server has ended").wait_for()
        assert page.get_by_role("button", name="Reload the page").is_visible()
        assert page.locator("#screen-consent").is_visible()
        shot(page, "phone-401")
        page.close()
