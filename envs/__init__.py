"""Goal-conditioned environments (Gymnasium API); importing this package registers them all."""

import os

# MuJoCo picks its GL backend when first imported: offscreen EGL unless the user chose one
# (MUJOCO_GL=osmesa works too, with Debian's libosmesa6)
os.environ.setdefault("MUJOCO_GL", "egl")

from envs.base import HuGEEnv, HuGEEnvLike
from envs.layout import LayoutError
from envs.registry import ENVS, make_env, register_all

register_all()

__all__ = ["ENVS", "HuGEEnv", "HuGEEnvLike", "LayoutError", "make_env"]
