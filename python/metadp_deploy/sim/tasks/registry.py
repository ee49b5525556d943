"""Task names → classes (imported lazily so that listing names needs no pybullet)."""

from __future__ import annotations

import importlib

from metadp_deploy.sim.plant import ArmPlant
from metadp_deploy.sim.tasks.base import Task
from metadp_deploy.sim.world import SimWorld

__all__ = ["TASK_NAMES", "TASK_ROBOTS", "make_task", "task_class"]

_CLASSES: dict[str, tuple[str, str]] = {
    "peg-insertion": ("metadp_deploy.sim.tasks.peg_insertion", "PegInsertion"),
    "square-peg": ("metadp_deploy.sim.tasks.square_peg", "SquarePeg"),
    "open-drawer": ("metadp_deploy.sim.tasks.open_drawer", "OpenDrawer"),
    "stack-blocks": ("metadp_deploy.sim.tasks.stack_blocks", "StackBlocks"),
}
#: task names in the order the CLI lists them
TASK_NAMES: tuple[str, ...] = tuple(_CLASSES)
#: the twin robot each task is defined for
TASK_ROBOTS: dict[str, str] = {
    "peg-insertion": "sim-ur3",
    "square-peg": "sim-panda",
    "open-drawer": "sim-panda",
    "stack-blocks": "sim-panda",
}


def task_class(name: str) -> type[Task]:
    """The class of task ``name`` (ValueError listing the known tasks otherwise)."""
    if name not in _CLASSES:
        raise ValueError(f"task: unknown task {name!r}; expected one of {list(TASK_NAMES)}")
    module, cls = _CLASSES[name]
    out: type[Task] = getattr(importlib.import_module(module), cls)
    return out


def make_task(name: str, world: SimWorld, plant: ArmPlant) -> Task:
    """Build task ``name`` in ``world`` for ``plant`` (ValueError for an unknown task or the wrong robot)."""
    return task_class(name)(world, plant)
