"""The PyBullet twin: UR3 and Panda, RGB-D cameras, tasks with scripted experts, the UR controller emulator.

The source lives in the repository's top-level ``sim/`` folder and is installed as
``metadp_deploy.sim`` (needs the ``sim`` extra: ``pip install 'metadp-deploy[sim]'``).

Importing this package does not import pybullet; the names below are loaded on first use::

    from metadp_deploy.sim import TwinEnv, SimUR3, SimPanda, make_sim_robot, TASK_NAMES

Modules: ``world`` (physics world), ``ur3_model`` (DH model and URDF), ``plant`` (joint-level plants),
``robots`` (the ``Robot`` interface), ``cameras``, ``expert``, ``tasks``, ``env``, ``demos``; see
``sim/README.md``.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["TASK_NAMES", "SimPanda", "SimUR3", "SimWorld", "TwinEnv", "make_sim_robot"]

_LAZY = {
    "TwinEnv": "metadp_deploy.sim.env",
    "SimUR3": "metadp_deploy.sim.robots",
    "SimPanda": "metadp_deploy.sim.robots",
    "make_sim_robot": "metadp_deploy.sim.robots",
    "SimWorld": "metadp_deploy.sim.world",
    "TASK_NAMES": "metadp_deploy.sim.tasks.registry",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'metadp_deploy.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
