"""The labelling page with a cookie the server no longer knows (a database reset, the same secret):
it starts a new session by itself and goes on labelling, instead of looping on errors.

Waits are locators, not ``wait_for_function``: the page's Content-Security-Policy refuses the
string evaluation that Playwright's polling of a function needs."""

import time
import uuid

import pytest
from sqlalchemy import select

from server.models import Annotator, Label
from server.security import ANNOTATOR_COOKIE
from tests.browser.chromium import VIEWPORTS
from trainer.queries import seed_queries

READY = "#app[data-state=ready]"


def labels_of(service) -> list[tuple[str, str]]:
    """(choice, the annotator's prolific_pid) of every stored label, oldest first."""
    with service.app.state.sessions() as session:
        return [(label.choice, annotator.prolific_pid) for label, annotator in session.execute(
            select(Label, Annotator).join(Annotator, Label.annotator_id == Annotator.id).order_by(Label.seq))]


def wait_until(probe, seconds: float = 20.0):
    deadline = time.time() + seconds
    while not (value := probe()) and time.time() < deadline:
        time.sleep(0.1)
    return value


@pytest.mark.slow
def test_a_cookie_for_a_missing_annotator_starts_a_new_session(service, browser):  # noqa: F811
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=3)
    ghost = service.app.state.signer.annotator_cookie(str(uuid.uuid4()))
    with LiveServer(service.app) as live:
        context = browser.new_context(viewport=VIEWPORTS["desktop"])
        context.add_cookies([{"name": ANNOTATOR_COOKIE, "value": ghost, "url": live.url}])
        page = context.new_page()
        page.goto(f"{live.url}/e/rooms?PROLIFIC_PID=pid-after-reset")
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#demographics-skip").click()
        page.locator(READY).wait_for()
        page.keyboard.press("ArrowLeft")
        page.locator("#progress", has_text="1 / ").wait_for()
        assert next(c["value"] for c in context.cookies() if c["name"] == ANNOTATOR_COOKIE) != ghost
        context.close()
    assert labels_of(service) == [("left", "pid-after-reset")]


@pytest.mark.slow
def test_an_annotator_gone_mid_session_gets_a_new_one_and_labels_on(service, browser):  # noqa: F811
    """The row goes while the page shows a pair (a reset under a running server): the answer is a
    401, the page starts a new session, and its next answer is stored."""
    from tests.utils.live_server import LiveServer

    seed_queries(service.broker, experiment="rooms", env_name="four_rooms", count=4)
    with LiveServer(service.app) as live:
        page = browser.new_page(viewport=VIEWPORTS["desktop"])
        page.goto(f"{live.url}/e/rooms?PROLIFIC_PID=pid-1")
        page.get_by_role("button", name="I agree, start").click()
        page.locator("#demographics-skip").click()
        page.locator(READY).wait_for()
        page.keyboard.press("ArrowLeft")
        page.locator("#progress", has_text="1 / ").wait_for()
        page.locator(READY).wait_for()
        shown = page.get_attribute("#img-left", "src")
        with service.app.state.sessions() as session:
            (first,) = session.scalars(select(Annotator)).all()
            session.delete(first)  # its label goes with it (ON DELETE CASCADE)
            session.commit()
        page.keyboard.press("ArrowRight")  # a 401, a new session, the same answer again: 410 (the old lease)
        page.locator(f'{READY} #img-left:not([src="{shown}"])').wait_for()  # the next pair, in the new session
        page.keyboard.press("ArrowDown")
        assert wait_until(lambda: labels_of(service)) == [("unknown", "pid-1")]
        page.close()
