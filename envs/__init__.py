"""Goal-conditioned environments (Gymnasium API); importing this package registers them all."""

from envs.layout import LayoutError
from envs.registry import ENVS, make_env, register_all

register_all()

__all__ = ["ENVS", "LayoutError", "make_env"]
