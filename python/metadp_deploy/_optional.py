"""Optional dependencies: one place that imports them and says which extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingDependencyError(ImportError):
    """An optional package is not installed; the message names the extra that provides it."""


def require_package(import_name: str, *, extra: str, dist_name: str | None = None) -> ModuleType:
    """Import ``import_name`` or raise :class:`MissingDependencyError` with an install hint.

    Args:
        import_name: the module to import, e.g. ``"pybullet"``.
        extra: the metadp-deploy extra that installs it, e.g. ``"sim"``.
        dist_name: the PyPI distribution name when it differs from ``import_name``.
    """
    try:
        return importlib.import_module(import_name)
    except ImportError as exc:
        name = dist_name or import_name
        raise MissingDependencyError(
            f"{name!r} is required for this feature but is not installed; "
            f"install it with: pip install 'metadp-deploy[{extra}]'"
        ) from exc
