"""Importers from other demonstration formats into an :class:`~metadp_deploy.data.EpisodeStore`.

- :func:`import_diffuser_actor`: 3D Diffuser Actor's packaged RLBench episodes (``{task}+{var}/ep{N}.dat``,
  blosc-compressed pickles); labels from the task schedules.
- :func:`import_rlbench`: raw RLBench/PerAct episode folders (``low_dim_obs.pkl`` + per-camera PNG folders);
  keyposes found with :func:`~metadp_deploy.data.keyposes.discover_keyposes`.

Both unpickle through a restricted unpickler (no RLBench needed; anything but the known classes is refused),
write each episode atomically and skip episodes already in the store, so an interrupted import resumes.
"""

from __future__ import annotations

import dataclasses

__all__ = ["DataImportError", "ImportReport", "import_diffuser_actor", "import_rlbench"]


class DataImportError(ValueError):
    """A source file is missing, truncated, corrupt or ill-formed (the message names file, episode, field)."""


@dataclasses.dataclass
class ImportReport:
    """What an import did.

    Attributes:
        written: names of the episodes written.
        skipped_existing: names already in the store (resumed runs).
        refused: ``(source, reason)`` for episodes that were not imported.
    """

    written: list[str] = dataclasses.field(default_factory=list)
    skipped_existing: list[str] = dataclasses.field(default_factory=list)
    refused: list[tuple[str, str]] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        """One line."""
        return (
            f"{len(self.written)} written, {len(self.skipped_existing)} already present, "
            f"{len(self.refused)} refused"
        )


from metadp_deploy.data.importers.diffuser_actor import import_diffuser_actor  # noqa: E402
from metadp_deploy.data.importers.rlbench import import_rlbench  # noqa: E402
