"""The offscreen MuJoCo renderer of an env: made on first use, closed with the env or at exit
(before the GL library goes away)."""

from __future__ import annotations

import atexit
import weakref

import mujoco


class OffscreenRenderer:
    def __init__(self, model, size: int):
        self.model, self.size = model, size
        self._renderer = None

    def get(self):
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            atexit.register(_close, weakref.ref(self))
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _close(ref) -> None:
    renderer = ref()
    if renderer is not None:
        renderer.close()
