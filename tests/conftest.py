import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def ray_cluster(tmp_path_factory):
    """A real two-node Ray cluster (tests/utils/ray_cluster.py), started once, for the tests that ask."""
    from tests.utils.ray_cluster import two_node_cluster

    with two_node_cluster(tmp_path_factory.mktemp("ray")) as address:
        yield address
