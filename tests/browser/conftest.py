"""Browser tests run against a real service; leases as in production (30 s)."""

from pathlib import Path

import pytest

from tests.browser.chromium import ARGS, CHROMIUM
from tests.utils.api import service_context


@pytest.fixture
def service():
    with service_context(lease_seconds=30.0) as service:
        yield service


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail("Chromium is missing: `apt-get install -y chromium` (scripts/setup.sh does it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield browser
        browser.close()
