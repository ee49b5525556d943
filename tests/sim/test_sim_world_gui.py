"""The GUI option of the twin: refused with a clear error when there is no display (never a crash)."""

from __future__ import annotations

import pytest

from metadp_deploy.sim.world import SimConfig, SimWorld


@pytest.mark.sim
def test_gui_without_display_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="no display"):
        SimWorld(SimConfig(gui=True))
    world = SimWorld(SimConfig(gui=False))  # the headless twin still opens
    world.close()
