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


def pytest_sessionfinish(session, exitstatus):
    """Close every offscreen renderer and GL context still alive while the GL library is: one left
    to the interpreter's exit is freed after EGL has terminated, which can crash the process (CI
    once saw a segfault after all 389 tests passed, turning a green run red)."""
    import gc
    import sys

    if os.environ.get("HUGE_TEST_STATUS_FILE"):  # (scripts/test.sh: the suite's verdict, kept apart from the exit)
        with open(os.environ["HUGE_TEST_STATUS_FILE"], "w") as f:
            f.write(str(int(exitstatus)))
    gc.collect()
    renderer = getattr(sys.modules.get("mujoco"), "Renderer", None)
    contexts = tuple(sys.modules[name].GLContext for name in ("mujoco.egl", "mujoco.osmesa", "mujoco.glfw")
                     if hasattr(sys.modules.get(name), "GLContext"))
    for obj in gc.get_objects():
        try:
            if renderer is not None and isinstance(obj, renderer):
                obj.close()  # (its GL context first, then MuJoCo's, as mujoco's own close does)
            elif contexts and isinstance(obj, contexts):
                obj.free()
        except Exception:  # noqa: BLE001 (already freed, or its display gone: nothing left to free)
            pass
