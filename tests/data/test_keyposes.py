"""Keypose discovery on hand-built trajectories; the expected keyframes are worked out in each test."""

from __future__ import annotations

import numpy as np
import pytest

from metadp_deploy.data import discover_keyposes

FAST = 1.0  # rad/s, above the 0.1 threshold


def traj(n: int, slow: list[int] = (), closed_from: int | None = None, d: int = 3):  # type: ignore[assignment]
    """``n`` frames moving fast except at ``slow``; gripper open, closed from ``closed_from`` on."""
    qd = np.full((n, d), FAST)
    qd[list(slow)] = 0.0
    g = np.ones(n)
    if closed_from is not None:
        g[closed_from:] = 0.0
    return g, qd


def test_single_stop_and_last_frame() -> None:
    # i=4 is slow, buffer 0, gripper steady, 4 < n-2 → stop; i=11 is the last frame. k0 = 0 first.
    g, qd = traj(12, slow=[4])
    assert discover_keyposes(g, qd) == [0, 4, 11]
    assert discover_keyposes(g, qd, include_first=False) == [4, 11]


def test_refractory_period() -> None:
    # Slow 4..9. i=4 stops and sets the buffer to 4; the test at i=5 sees 4 > 0 → no stop, buffer 3;
    # i=6: 3 → 2; i=7: 2 → 1; i=8: 1 → 0; i=9: 0 <= 0 and slow → stop. Last frame 15.
    g, qd = traj(16, slow=[4, 5, 6, 7, 8, 9])
    assert discover_keyposes(g, qd) == [0, 4, 9, 15]
    # Refractory 2: stop at 4, i=5 (buffer 2 → 1), i=6 (1 → 0), i=7 stops (buffer 2), i=8 (2 → 1),
    # i=9 (1 → 0, blocked), i=10 is fast. → [0, 4, 7, 15]
    assert discover_keyposes(g, qd, refractory=2) == [0, 4, 7, 15]
    # The paper's wording: one stop where the run of slow frames reaches 4 (frames 4, 5, 6, 7 → 7).
    assert discover_keyposes(g, qd, rule="consecutive") == [0, 7, 15]
    assert discover_keyposes(g, qd, rule="consecutive", stop_frames=6) == [0, 9, 15]


def test_gripper_change_and_steady_condition() -> None:
    # Open 0..6, closed 7..13. i=7: open state changes → keypose 7.
    # Slow at 6: gripper at 7 differs from 6 → not steady. Slow at 8: gripper at 6 (i-2) differs from 7
    # (i-1) → not steady. Slow at 9: 10, 9, 8, 7 all closed → stop. Last frame 13.
    g, qd = traj(14, slow=[6, 8, 9], closed_from=7)
    assert discover_keyposes(g, qd) == [0, 7, 9, 13]


def test_second_to_last_frame_and_final_deduplication() -> None:
    # Slow at n-2 = 8: never a stop (condition c). Keyposes: last frame only.
    g, qd = traj(10, slow=[8])
    assert discover_keyposes(g, qd) == [0, 9]
    # Gripper closes at 8 = n-2 → keyposes 8, 9 are adjacent → 8 is dropped.
    g, qd = traj(10, closed_from=8)
    assert discover_keyposes(g, qd) == [0, 9]
    # Closing at 6 keeps it (6 and 9 are not adjacent).
    g, qd = traj(10, closed_from=6)
    assert discover_keyposes(g, qd) == [0, 6, 9]


def test_clamped_vs_wrapped_indices() -> None:
    # Open 0..7, closed 8..9; slow at frame 1.
    # 3DDA clamp: gripper at max(0, -1) = 0 equals frame 1 → steady → stop at 1. Then 8 (change) and 9
    # (last) are adjacent → 8 dropped. → [0, 1, 9]
    # PerAct/ARM wrap: i-2 = -1 → last frame (closed) differs from frame 0 (open) → not steady. → [0, 9]
    g, qd = traj(10, slow=[1], closed_from=8)
    assert discover_keyposes(g, qd) == [0, 1, 9]
    assert discover_keyposes(g, qd, wrap_indices=True) == [0, 9]


def test_threshold_is_inclusive_and_all_joints_count() -> None:
    g, qd = traj(12)
    qd[4] = [0.1, -0.1, 0.05]  # |v| <= 0.1 on every joint → slow
    qd[9] = [0.0, 0.0, 0.11]  # one joint above → not slow
    assert discover_keyposes(g, qd) == [0, 4, 11]
    # With 0.2, frame 9 is slow too; the buffer set at 4 is back to 0 at 9 (4 → 3, 2, 1, 0) → stop at 9.
    assert discover_keyposes(g, qd, velocity_threshold=0.2) == [0, 4, 9, 11]


def test_tiny_trajectories() -> None:
    assert discover_keyposes(np.ones(1), np.zeros((1, 6))) == [0]
    assert discover_keyposes(np.ones(2), np.zeros((2, 6))) == [0, 1]
    assert discover_keyposes(np.ones(0), np.zeros((0, 6))) == []


def test_bad_input() -> None:
    with pytest.raises(ValueError, match=r"joint_velocities: expected shape \(5, D\)"):
        discover_keyposes(np.ones(5), np.zeros((4, 7)))
    with pytest.raises(ValueError, match="expected finite"):
        discover_keyposes(np.ones(3), np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match="rule"):
        discover_keyposes(np.ones(3), np.zeros((3, 2)), rule="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="refractory"):
        discover_keyposes(np.ones(3), np.zeros((3, 2)), refractory=-1)
