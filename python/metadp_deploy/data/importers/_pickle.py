"""A restricted unpickler: a pickle is code, so only a fixed list of known globals may be loaded.

Allowed: numpy array/scalar reconstruction, plain containers, torch tensors (whose inner storage bytes are
read with ``torch.load(weights_only=True)``), and the RLBench classes ``Demo`` / ``Observation``, mapped to
the local stand-ins :class:`RLBenchDemo` / :class:`RLBenchObservation` (attribute bags), so RLBench itself is
never imported. Any other global raises :class:`UnsafePickleError` naming the file and the class.
"""

from __future__ import annotations

import collections
import io
import pickle
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

__all__ = ["RLBenchDemo", "RLBenchObservation", "UnsafePickleError", "restricted_loads"]


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global that is not on the allow-list."""


class _AttrBag:
    """Accepts the pickled ``__dict__`` (BUILD) and nothing else."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots) form
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(
                f"{type(self).__name__}: expected an attribute dict, got {type(state).__name__}"
            )
        self.__dict__.update({str(k): v for k, v in state.items()})

    def __repr__(self) -> str:
        return f"{type(self).__name__}({sorted(self.__dict__)})"


class RLBenchDemo(_AttrBag):
    """Stand-in for ``rlbench.demo.Demo``: ``_observations`` (list of :class:`RLBenchObservation`),
    ``random_seed``, ``variation_number`` (when present)."""

    def observations(self) -> list[Any]:
        """The observation list."""
        obs = self.__dict__.get("_observations")
        if not isinstance(obs, list):
            raise pickle.UnpicklingError("Demo: attribute '_observations' is missing or not a list")
        return obs


class RLBenchObservation(_AttrBag):
    """Stand-in for ``rlbench.backend.observation.Observation``: ``gripper_pose``, ``gripper_open``,
    ``joint_velocities``, ``joint_positions``, ``misc`` and the other attributes as pickled."""


def _load_storage(data: bytes) -> Any:
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TypedStorage deprecation inside torch
        return torch.load(io.BytesIO(data), weights_only=True)


def _reconstructor(cls: type, base: type, state: Any) -> Any:
    """``copyreg._reconstructor`` limited to our stand-in classes."""
    if cls not in (RLBenchDemo, RLBenchObservation) or base is not object or state is not None:
        raise UnsafePickleError(f"copyreg._reconstructor called with {cls!r}, {base!r}")
    return object.__new__(cls)


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    if encoding != "latin1" or not isinstance(text, str):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _numpy_globals() -> dict[tuple[str, str], Any]:
    from numpy._core import multiarray, numeric

    out: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for mod in ("numpy.core", "numpy._core"):
        out[(f"{mod}.multiarray", "_reconstruct")] = multiarray._reconstruct
        out[(f"{mod}.multiarray", "scalar")] = multiarray.scalar
        out[(f"{mod}.numeric", "_frombuffer")] = numeric._frombuffer  # type: ignore[attr-defined]
    return out


def _torch_globals() -> dict[tuple[str, str], Any]:
    import torch._utils

    return {
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch.storage", "_load_from_bytes"): _load_storage,
    }


_BASE: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _codecs_encode,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("builtins", "object"): object,
    ("rlbench.demo", "Demo"): RLBenchDemo,
    ("rlbench.backend.observation", "Observation"): RLBenchObservation,
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, data: bytes, where: str, allowed: Mapping[tuple[str, str], Any]) -> None:
        super().__init__(io.BytesIO(data))
        self._where = where
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._where}: the pickle names {module}.{name}, which is not an allowed class "
                "(only numpy arrays, torch tensors, plain containers and RLBench Demo/Observation are loaded)"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._where}: the pickle uses persistent ids, which are not allowed")


def restricted_loads(data: bytes, *, where: str, torch_tensors: bool = False) -> Any:
    """Unpickle ``data`` with the allow-list.

    Args:
        data: the pickle bytes.
        where: file name for error messages.
        torch_tensors: also allow torch tensors (3D Diffuser Actor's packaged episodes contain some).

    Raises:
        UnsafePickleError: a global outside the allow-list.
        pickle.UnpicklingError: truncated or corrupt data (message names ``where``).
    """
    allowed: dict[tuple[str, str], Callable[..., Any] | type] = {**_BASE, **_numpy_globals()}
    if torch_tensors:
        allowed.update(_torch_globals())
    try:
        return _Unpickler(data, where, allowed).load()
    except UnsafePickleError:
        raise
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
    ) as exc:
        raise pickle.UnpicklingError(
            f"{where}: corrupt or truncated pickle ({type(exc).__name__}: {exc})"
        ) from exc
    except RuntimeError as exc:  # torch.load of a broken storage blob
        raise pickle.UnpicklingError(f"{where}: corrupt pickle ({exc})") from exc
