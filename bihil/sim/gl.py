"""MuJoCo's OpenGL platform: chosen once per process, when `mujoco` is first imported (from MUJOCO_GL)."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from typing import Any


def select_gl_backend(sim_cfg: Mapping[str, Any]) -> None:
    """Make the config's backend (`sim.render_backend`, and Mesa's `sim.software_gl_threads`) the default
    before mujoco is imported; a MUJOCO_GL already in the environment wins. Without it a headless machine
    gets GLFW, which needs a display. Once mujoco is imported the choice is made: `Cameras` then reports
    a backend that cannot render."""
    os.environ.setdefault("LP_NUM_THREADS", str(sim_cfg["software_gl_threads"]))
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", str(sim_cfg["render_backend"]))
