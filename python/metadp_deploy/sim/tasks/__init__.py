"""Twin tasks: ``peg-insertion`` (UR3), ``square-peg``, ``open-drawer`` and ``stack-blocks`` (Panda).

Use :func:`make_task` (or :data:`TASKS`) to build one by name; see :mod:`.base` for the interface.
"""

from __future__ import annotations

from metadp_deploy.sim.tasks.base import Task
from metadp_deploy.sim.tasks.registry import TASK_NAMES, TASK_ROBOTS, make_task, task_class

__all__ = ["TASK_NAMES", "TASK_ROBOTS", "Task", "make_task", "task_class"]
