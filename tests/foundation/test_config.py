"""Typed TOML configuration: conversion, validation messages that name the field, round trip."""

from __future__ import annotations

import dataclasses
import enum
from pathlib import Path
from typing import Literal

import pytest

from metadp_deploy.config import ConfigError, from_dict, load_toml, to_dict


class Mode(enum.Enum):
    FAST = "fast"
    SAFE = "safe"


@dataclasses.dataclass(frozen=True)
class Limits:
    speed: float = 0.25
    accel: float = 1.0

    def __post_init__(self) -> None:
        if self.speed <= 0:
            raise ValueError(f"speed must be > 0, got {self.speed}")


@dataclasses.dataclass(frozen=True)
class Cfg:
    name: str
    steps: int = 10
    mode: Mode = Mode.SAFE
    kind: Literal["a", "b"] = "a"
    bounds: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tags: list[str] = dataclasses.field(default_factory=list)
    limits: Limits = dataclasses.field(default_factory=Limits)
    out: Path | None = None


def test_round_trip(tmp_path: Path) -> None:
    cfg = from_dict(
        Cfg,
        {
            "name": "x",
            "steps": 3,
            "mode": "fast",
            "bounds": [1, 2, 3.5],
            "limits": {"speed": 0.5},
            "out": "o",
        },
    )
    assert cfg.mode is Mode.FAST and cfg.bounds == (1.0, 2.0, 3.5) and cfg.limits.speed == 0.5
    assert cfg.out == Path("o")
    assert from_dict(Cfg, to_dict(cfg)) == cfg
    p = tmp_path / "c.toml"
    p.write_text('[run]\nname = "y"\nkind = "b"\n[run.limits]\naccel = 2\n')
    loaded = load_toml(Cfg, p, table="run")
    assert loaded.kind == "b" and loaded.limits.accel == 2.0


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({}, "name: required key is missing"),
        ({"name": "x", "stepz": 1}, r"unknown key\(s\) \['stepz'\]"),
        ({"name": "x", "steps": "10"}, "steps: expected int, got str '10'"),
        ({"name": "x", "steps": True}, "steps: expected int, got bool"),
        ({"name": "x", "mode": "turbo"}, r"mode: expected one of \['fast', 'safe'\]"),
        ({"name": "x", "kind": "c"}, r"kind: expected one of \['a', 'b'\]"),
        ({"name": "x", "bounds": [1, 2]}, "bounds: expected 3 items, got 2"),
        ({"name": "x", "tags": [1]}, r"tags\[0\]: expected str"),
        ({"name": "x", "limits": {"speed": -1}}, "limits: speed must be > 0"),
        ({"name": "x", "limits": 3}, "limits: expected a table"),
    ],
)
def test_errors_name_the_field(data: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        from_dict(Cfg, data)


def test_load_toml_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_toml(Cfg, bad)
    other = tmp_path / "other.toml"
    other.write_text('name = "x"\n')
    with pytest.raises(ConfigError, match=r"missing table \[run\]"):
        load_toml(Cfg, other, table="run")
    with pytest.raises(FileNotFoundError):
        load_toml(Cfg, tmp_path / "missing.toml")
