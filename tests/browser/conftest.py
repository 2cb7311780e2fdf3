"""Browser tests run against a real service; leases as in production (30 s)."""

import pytest

from tests.utils.api import service_context


@pytest.fixture
def service():
    with service_context(lease_seconds=30.0) as service:
        yield service
