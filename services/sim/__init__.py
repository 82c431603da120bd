"""The simulated world: dual-arm UR5 twin and master rig, the bottle-cap task, the scripted demonstrator.

MuJoCo picks its OpenGL backend when it is first imported, so the headless EGL backend is chosen here,
before any module of this package imports mujoco; a caller that set MUJOCO_GL (osmesa, glfw) keeps it.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
