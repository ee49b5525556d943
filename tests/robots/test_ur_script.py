"""The control program generator and the reverse-interface message format."""

from __future__ import annotations

import struct

import pytest

from metadp_deploy.robots.ur.constants import ControlMode
from metadp_deploy.robots.ur.reverse import pack_message
from metadp_deploy.robots.ur.script import ControlProgramConfig, clamp_read_timeout_ms, render_control_program
from metadp_deploy.sim.ur_emulator.urscript import parse_program


def test_message_layout_is_eight_big_endian_int32() -> None:
    msg = pack_message(20, (0.1, -0.2, 1.5, -3.14159, 0.0, 2.0), ControlMode.SERVOJ)
    assert len(msg) == 32
    assert struct.unpack(">8i", msg) == (20, 100000, -200000, 1500000, -3141590, 0, 2000000, 1)


@pytest.mark.parametrize(
    ("values", "timeout", "match"),
    [
        ((float("nan"), 0, 0, 0, 0, 0), 20, "not finite"),
        ((3000.0, 0, 0, 0, 0, 0), 20, "int32"),
        ((0, 0, 0, 0, 0), 20, "6 values"),
        ((0, 0, 0, 0, 0, 0), 0, "timeout_ms"),
    ],
)
def test_invalid_messages_are_refused(values: tuple[float, ...], timeout: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        pack_message(timeout, values, ControlMode.SERVOJ)


def test_program_is_a_valid_urscript_program() -> None:
    text = render_control_program(
        ControlProgramConfig(host="127.0.0.1", port=50001, gain=2000, lookahead_time=0.03)
    )
    assert text.startswith("def metadp_control():\n") and text.endswith("end\n")
    assert all(line == line.rstrip() for line in text.splitlines())
    program = parse_program(text)
    assert program.name == "metadp_control" and program.kind == "def"
    assert 'socket_open("127.0.0.1", 50001, "metadp_reverse")' in text
    assert "lookahead_time=0.03, gain=2000.0" in text
    assert "stopj(4.0)" in text


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gain": 50.0}, "gain"),
        ({"gain": 2500.0}, "gain"),
        ({"lookahead_time": 0.01}, "lookahead_time"),
        ({"lookahead_time": 0.3}, "lookahead_time"),
        ({"host": "robot.local"}, "IPv4"),
        ({"port": 0}, "port"),
        ({"step_time": 0.0}, "step_time"),
    ],
)
def test_config_ranges_are_enforced(kwargs: dict[str, object], match: str) -> None:
    base: dict[str, object] = {"host": "127.0.0.1", "port": 50001}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ControlProgramConfig(**base)  # type: ignore[arg-type]


def test_read_timeout_clamp() -> None:
    assert clamp_read_timeout_ms(1, 0.008) == 8
    assert clamp_read_timeout_ms(500, 0.002) == 200
    assert clamp_read_timeout_ms(50, 0.002) == 50
