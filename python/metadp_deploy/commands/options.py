"""The options every command shares, defined once so that a name means one thing everywhere (``docs/cli.md``).

- ``--json``: machine output, one JSON object on the last line of standard output (text otherwise).
- ``--force``: replace an existing output file or folder (refused otherwise, as a usage error).
- ``--device``: torch device; ``auto`` (the default everywhere) is the first CUDA device when there is one,
  else the CPU.
- ``--seed``: the first seed of what the command draws (scenes, poses, noise); the default says which.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from metadp_deploy.commands import UsageError

__all__ = [
    "EVAL_SEED",
    "add_device",
    "add_force",
    "add_json",
    "add_seed",
    "refuse_overwrite",
    "resolve_device",
]

#: The first seed of evaluation episodes (``run``, ``eval``): scenes no shipped demonstration used.
EVAL_SEED = 1000


def add_json(parser: argparse.ArgumentParser, what: str = "the result") -> None:
    """``--json``: print ``what`` as one JSON object on the last line of standard output."""
    parser.add_argument(
        "--json", action="store_true", help=f"print {what} as one JSON line (last line of stdout)"
    )


def add_force(parser: argparse.ArgumentParser, what: str = "--out") -> None:
    """``--force``: replace an existing ``what``."""
    parser.add_argument("--force", action="store_true", help=f"replace {what} if it exists")


def refuse_overwrite(path: Path | None, force: bool, option: str = "--out") -> None:
    """Raise :class:`UsageError` when ``path`` exists and ``--force`` was not given."""
    if path is not None and path.exists() and not force:
        raise UsageError(f"{option}: {path} exists (pass --force to replace it)")


def add_device(parser: argparse.ArgumentParser) -> None:
    """``--device`` with the default ``auto``."""
    parser.add_argument(
        "--device",
        default="auto",
        help="torch device: auto (CUDA if available, else CPU; default), cpu, cuda:N",
    )


def resolve_device(name: str) -> str:
    """``auto`` → ``cuda`` when a CUDA device is available, else ``cpu``; anything else is checked by torch.

    Raises:
        UsageError: torch does not know the device, or CUDA was asked for and there is none.
    """
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise UsageError(f"--device: {exc}") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: this machine has no CUDA device (use cpu or auto)")
    return name


def add_denoise_steps(parser: argparse.ArgumentParser, what: str = "denoising steps per keypose") -> None:
    """``--denoise-steps`` (0: the checkpoint's); check it with :func:`denoise_steps_problem`."""
    parser.add_argument("--denoise-steps", type=int, default=0, help=f"{what} (0: the checkpoint's; default)")


def denoise_steps_problem(value: int) -> str | None:
    """The usage problem of a ``--denoise-steps`` value, or None when it is valid."""
    return None if value >= 0 else f"--denoise-steps: expected >= 0 (0: the checkpoint's), got {value}"


def add_samples(parser: argparse.ArgumentParser) -> None:
    """``--samples`` (0: the policy node's default); check it with :func:`samples_problem`."""
    parser.add_argument(
        "--samples",
        type=int,
        default=0,
        help="keyposes the policy samples per step, of which it returns the consensus (0: the policy's "
        "default, 16; 1: a single sample)",
    )


def samples_problem(value: int) -> str | None:
    """The usage problem of a ``--samples`` value, or None when it is valid."""
    from metadp_deploy.runtime.messages import MAX_SAMPLES

    if 0 <= value <= MAX_SAMPLES:
        return None
    return f"--samples: expected 0..{MAX_SAMPLES} (0: the policy's default), got {value}"


def effective_samples(value: int) -> int:
    """The samples a ``--samples`` value means (0: the policy node's default)."""
    from metadp_deploy.runtime.predictor import DEFAULT_SAMPLES

    return value or DEFAULT_SAMPLES


def add_recovery(parser: argparse.ArgumentParser) -> None:
    """``--recovery``: follow the task's recovery rules (off by default)."""
    parser.add_argument(
        "--recovery",
        action="store_true",
        help="follow the task's recovery rules (meta_labels.toml: back to an earlier stage on what the robot "
        "measures, e.g. an empty gripper after grasp)",
    )


def add_approach(parser: argparse.ArgumentParser) -> None:
    """``--approach`` / ``--no-approach``: follow the task's approach rules (on by default)."""
    parser.add_argument(
        "--approach",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="follow the task's approach rules (meta_labels.toml: a stage's keypose keeps parts of the TCP "
        "pose it starts from, e.g. peg-insertion's release goes straight down where pre-release arrived); "
        "on by default, --no-approach runs the keyposes as predicted",
    )


def add_seed(parser: argparse.ArgumentParser, default: int, what: str) -> None:
    """``--seed`` with its default and what it seeds."""
    parser.add_argument("--seed", type=int, default=default, help=f"{what} (default {default})")
