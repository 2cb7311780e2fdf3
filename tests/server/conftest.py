"""API tests run against a real service; leases are short so expiry can be tested."""

import pytest

from tests.utils.api import service_context


@pytest.fixture
def service():
    with service_context(lease_seconds=1.0) as service:
        yield service
