"""The labelling page in Debian's Chromium, driven by Playwright, on a phone and a desktop viewport.

Screenshots of every screen are kept in test-artifacts/browser/ (look at them).
"""


import pytest
from sqlalchemy import select, update

from server.models import Annotator, Label
from tests.browser.chromium import ARTIFACTS, VIEWPORTS, answer_demographics
from trainer.queries import seed_queries


@pytest.mark.slow
@pytest.mark.parametrize("device", ["phone", "desktop"])
def test_an_annotator_labels_three_pairs_by_click_and_three_by_keyboard(service, browser, device):
    from tests.utils.live_server import LiveServer

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=8)
    with LiveServer(service.app) as live:
        page = browser.new_page(viewport=VIEWPORTS[device], is_mobile=device == "phone")
        shot = lambda name: page.screenshot(path=str(ARTIFACTS / f"{device}-{name}.png"), full_page=True)  # noqa: E731
        page.goto(f"{live.url}/e/rooms")
        page.get_by_role("button", name="I agree, start").wait_for()
        shot("1-consent")
        page.get_by_role("button", name="I agree, start").click()
        answer_demographics(page)
        shot("2-demographics")
        page.get_by_role("button", name="Continue").click()
        page.locator("#screen-label").wait_for(state="visible")
        page.wait_for_function("() => document.getElementById('img-left').complete")
        shot("3-pair")
        ready = "#app[data-state=ready]"
        for i, choice in enumerate(["left", "right", "unknown"]):  # three answers by click
            page.locator(ready).wait_for()
            page.locator(f"button.answer.{choice}").click()
            page.wait_for_function(f"() => document.getElementById('progress').textContent.startsWith('{i + 1} /')")
        for i, key in enumerate(["ArrowLeft", "ArrowDown", "ArrowRight"]):  # and three by keyboard
            page.locator(ready).wait_for()
            page.keyboard.press(key)
            page.wait_for_function(f"() => document.getElementById('progress').textContent.startsWith('{i + 4} /')")
        shot("4-after-six")
        # two queries left; answer them and the page says nothing is waiting
        for i in range(2):
            page.locator(ready).wait_for()
            page.keyboard.press("ArrowLeft")
            page.wait_for_function(f"() => document.getElementById('progress').textContent.startsWith('{i + 7} /')")
        page.locator("#screen-wait").wait_for(state="visible")
        shot("5-waiting")
        page.close()

    with service.app.state.sessions() as session:
        labels = list(session.scalars(select(Label).order_by(Label.seq)))
        assert [label.choice for label in labels] == ["left", "right", "unknown", "left", "unknown", "right",
                                                      "left", "left"]
        assert all(label.response_ms is not None and label.response_ms >= 0 for label in labels)
        annotator = session.get(Annotator, labels[0].annotator_id)
        assert (annotator.country, annotator.gender, annotator.age_group) == ("Spain", "Prefer not to say", "25-34")
        assert len({label.annotator_id for label in labels}) == 1


@pytest.mark.slow
def test_the_admin_page_shows_labels_and_escapes_what_annotators_typed(service, browser):
    from tests.utils.live_server import LiveServer

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    annotator = service.new_annotator()
    attack = "<script>alert(1)</script>"
    assert annotator.put("/api/v1/annotators/me/demographics", json={"country": attack, "gender": "Woman"}).status_code == 200
    # the API now stores a value outside the form's options as "Other": put it in the row as an
    # older server would have stored it
    with service.app.state.sessions() as session:
        session.execute(update(Annotator).values(country=attack))
        session.commit()
    for choice in ("left", "right", "unknown"):
        body = annotator.get("/api/v1/experiments/rooms/queries/next").json()
        annotator.post(f"/api/v1/queries/{body['query_id']}/label", json={"choice": choice, "response_ms": 900})
    annotator_id = annotator.get("/api/v1/annotators/me").json()["annotator_id"]
    service.broker.publish_reliability("rooms", {annotator_id: 0.25})  # as a trainer's reliability model would
    with LiveServer(service.app) as live:
        page = browser.new_page(viewport=VIEWPORTS["desktop"])
        dialogs = []
        page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        page.goto(f"{live.url}/admin")
        page.fill("input[name=token]", service.settings.admin_token)
        page.get_by_role("button", name="Log in").click()
        page.wait_for_function("() => document.getElementById('labels-total').textContent === '3'")
        page.get_by_text(attack).wait_for()
        page.screenshot(path=str(ARTIFACTS / "desktop-6-admin.png"), full_page=True)
        assert dialogs == [], "a script from the demographics ran"
        assert page.locator("#labels-unknown").text_content() == "1"
        assert page.locator("#experiments tr").count() == 1
        cells = page.locator("#annotators tr td").all_text_contents()
        assert cells[-1] == "25%"  # the trainer's estimate, beside the oracle agreement
        page.close()


@pytest.mark.slow
@pytest.mark.parametrize("env_name", ["pusher", "kitchen", "block_stacking", "bandu"])
def test_robot_env_queries_show_on_the_labelling_page(service, browser, env_name):
    """`huge queries seed` for a robot env: the pair a person sees (kept as a screenshot)."""
    from tests.utils.live_server import LiveServer

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    seed_queries(service.broker, experiment=env_name, env_name=env_name, count=2)
    with LiveServer(service.app) as live:
        page = browser.new_page(viewport=VIEWPORTS["desktop"])
        page.goto(f"{live.url}/e/{env_name}")
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#demographics-skip").click()
        page.locator("#screen-label").wait_for(state="visible")
        for which in ("goal", "left", "right"):
            page.wait_for_function(f"() => document.getElementById('img-{which}').complete "
                                   f"&& document.getElementById('img-{which}').naturalWidth >= 128")
        page.screenshot(path=str(ARTIFACTS / f"query-{env_name}.png"), full_page=True)
        page.locator("#app[data-state=ready]").wait_for()
        page.keyboard.press("ArrowLeft")
        page.wait_for_function("() => document.getElementById('progress').textContent.startsWith('1 /')")
        page.close()
    with service.app.state.sessions() as session:
        assert list(session.scalars(select(Label.choice))) == ["left"]
