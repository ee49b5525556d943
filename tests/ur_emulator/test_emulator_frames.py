"""The emulator's realtime frame bytes."""

from __future__ import annotations

import time

import numpy as np

from metadp_deploy.robots.ur.realtime import field_offset, parse_realtime_frame
from metadp_deploy.sim.ur_emulator import frames


def _sample() -> frames.RealtimeSample:
    z = np.zeros(6)
    return frames.RealtimeSample(
        time=1.0, q_target=z, qd_target=z, qdd_target=z, q_actual=z + 0.5, qd_actual=z,
        tool_vector_actual=z, tcp_speed_actual=z, tool_vector_target=z, robot_mode=7, safety_mode=1,
        program_state=1, send_time=-1.0,
    )  # fmt: skip


def test_realtime_frames_are_stamped_at_the_send() -> None:
    """``stamp_send_time`` puts the monotonic time of the call in ``test_value`` and changes nothing else."""
    built = frames.build_realtime_frame(_sample(), (5, 9))
    assert parse_realtime_frame(built).test_value == -1.0
    before = time.monotonic()
    stamped = frames.stamp_send_time(built)
    after = time.monotonic()
    state = parse_realtime_frame(stamped)
    assert before <= state.test_value <= after
    assert len(stamped) == len(built)
    np.testing.assert_array_equal(state.q_actual, np.full(6, 0.5))
    off = field_offset("test_value")
    assert stamped[:off] == built[:off] and stamped[off + 8 :] == built[off + 8 :]
    assert frames.stamp_send_time(b"") == b""  # the empty frame of a failed cycle stays empty


def test_a_late_cycle_counts_a_close_frame() -> None:
    """A cycle held up for 1.5 periods sends its frame less than half a period before the next one."""
    from metadp_deploy.sim.ur_emulator import EmulatorConfig, EmulatorPorts, UREmulator

    with UREmulator(EmulatorConfig(ports=EmulatorPorts.free(), plant="kinematic")) as emu:
        ctl = emu.controller
        time.sleep(0.2)
        before = ctl.stats().close_frames
        for _ in range(5):
            with ctl._cond:  # the clock's next cycle waits for this lock
                time.sleep(1.5 * ctl.period)
            time.sleep(10 * ctl.period)
        assert ctl.stats().close_frames >= before + 1
