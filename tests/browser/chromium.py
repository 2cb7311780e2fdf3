"""Debian's Chromium as the browser tests launch it (Playwright never downloads one), and where
their screenshots go."""

from pathlib import Path

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "browser"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORTS = {"phone": {"width": 360, "height": 740}, "desktop": {"width": 1280, "height": 800}}
# wait_for_function takes functions ("() => ..."): Playwright evaluates a bare expression again on
# every poll, which the pages' Content-Security-Policy (no 'unsafe-eval') refuses


def answer_demographics(page) -> None:
    """Fill the demographics form as the browser tests' participant does (Continue is theirs)."""
    page.locator("#screen-demographics").wait_for(state="visible")
    page.select_option("select[name=country]", "Spain")
    page.select_option("select[name=gender]", "Prefer not to say")
    page.select_option("select[name=age_group]", "25-34")
