"""Checkpoints are data: every checkpoint the package opens is read here with
``torch.load(weights_only=True)``, which rebuilds dicts, lists, tuples, numbers, strings and
tensors and refuses everything else (no object of the file's choosing is built, no code runs).

Checkpoints written before this rule stored numpy's RNG state as an ``ndarray``;
:func:`convert_checkpoint` (``volsplat-cl convert-checkpoint``) rewrites such a file as plain
data, trusting numpy arrays of numbers and nothing more.
"""
from __future__ import annotations

import os
import pickle
from typing import Any, Dict, List, Set

import numpy as np
import torch

from .io import atomic_output


class CheckpointError(ValueError):
    """A checkpoint that cannot be opened as plain data; the message names the file and why."""


def load_plain(path: str, what: str = "checkpoint", error: type = None) -> Any:
    """What ``torch.save`` stored at ``path``, read as plain data only (tensors on the CPU);
    ``error`` (a ValueError subclass, default :class:`CheckpointError`) carries a one-line
    refusal naming ``what`` and the file."""
    error = error or CheckpointError
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        needed = _unsafe_globals(path)
        hint = (f"; a checkpoint of an earlier volsplat-cl converts with `volsplat-cl "
                f"convert-checkpoint {path} NEW.pt`" if what == "checkpoint" and needed
                and needed <= _NUMPY_ARRAY_GLOBAL_NAMES else "")
        raise error(f"{what} {path} is refused: it is not plain data (it needs "
                    f"{_listed(needed)}, and building that could run code){hint}") from None
    except Exception as exc:  # zip, pickle and storage errors of a damaged file
        raise error(f"{what} {path} could not be read "
                    f"({type(exc).__name__}: {first_line(exc)})") from None


def read_checkpoint(path: str) -> Dict[str, Any]:
    """The dict stored at ``path`` (tensors on the CPU), read as plain data only."""
    state = load_plain(path)
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"checkpoint {path} is not a volsplat-cl checkpoint (a dict of "
                              f"named entries), got {type(state).__name__}")
    return state


def _unsafe_globals(path: str) -> Set[str]:
    """The globals a refused file asks for, read from its pickle opcodes (nothing is built)."""
    try:
        return set(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # noqa: BLE001 - only for the message; the load has already failed
        return set()


def _listed(names: Set[str]) -> str:
    # a name comes from the file: it may be long or hold newlines
    shown = [" ".join(n.split())[:60] for n in sorted(names)[:4]]
    return ", ".join(shown) if shown else "objects other than tensors and plain values"


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (library errors span many lines)."""
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else "no detail"


# ------------------------------------------------------------------------- RNG state as data

def numpy_rng_state() -> Dict[str, Any]:
    """``np.random.get_state()`` as plain data (the key as an int64 tensor)."""
    return _numpy_rng_as_data(np.random.get_state())


def _numpy_rng_as_data(state: tuple) -> Dict[str, Any]:
    name, key, pos, has_gauss, cached = state
    return {"bit_generator": str(name), "key": torch.from_numpy(key.astype(np.int64)),
            "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def set_numpy_rng_state(state: Dict[str, Any]) -> None:
    np.random.set_state((state["bit_generator"], state["key"].numpy().astype(np.uint32),
                         state["pos"], state["has_gauss"], state["cached_gaussian"]))


# ------------------------------------------------------------------------- conversion

# What conversion trusts: numpy arrays of numbers. An ndarray is rebuilt from its dtype, shape
# and raw bytes; an object array would need further globals and stays refused.
_NUMPY_ARRAY_GLOBALS = [np._core.multiarray._reconstruct if hasattr(np, "_core")
                        else np.core.multiarray._reconstruct, np.ndarray, np.dtype]
_NUMPY_ARRAY_GLOBAL_NAMES = {"numpy.ndarray", "numpy.dtype", "numpy._core.multiarray._reconstruct",
                             "numpy.core.multiarray._reconstruct"}
TRUSTED_FOR_CONVERSION = "numpy arrays of numbers (numpy.ndarray, numpy.dtype, " \
                         "numpy.core.multiarray._reconstruct); nothing else"


def convert_checkpoint(src: str, dst: str) -> List[str]:
    """Rewrite checkpoint ``src`` as plain data at ``dst`` (atomically): numpy's RNG state becomes
    the form :func:`numpy_rng_state` stores, every other numpy array a tensor. Only
    :data:`TRUSTED_FOR_CONVERSION` is admitted on top of plain data; anything else is refused
    as :func:`read_checkpoint` refuses it. Returns the entries converted (paths like
    ``rng.numpy``)."""
    if not os.path.isfile(src):
        raise FileNotFoundError(f"checkpoint {src} does not exist")
    dtype_classes = {type(np.dtype(t)) for t in np.sctypeDict.values()
                     if np.dtype(t).kind in "biufc"}
    try:
        with torch.serialization.safe_globals(_NUMPY_ARRAY_GLOBALS + sorted(dtype_classes, key=str)):
            state = torch.load(src, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        needed = _unsafe_globals(src) - _NUMPY_ARRAY_GLOBAL_NAMES
        raise CheckpointError(f"checkpoint {src} is refused: beyond numpy arrays it needs "
                              f"{_listed(needed)}, and building that could run code") from None
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"checkpoint {src} could not be read "
                              f"({type(exc).__name__}: {first_line(exc)})") from None
    converted: List[str] = []
    try:
        plain = _to_plain(state, "", converted)
    except (CheckpointError, RecursionError) as exc:
        raise CheckpointError(f"checkpoint {src}: {first_line(exc)}") from None
    with atomic_output(dst, ".pt") as tmp:
        torch.save(plain, tmp)
        read_checkpoint(tmp)  # what was written is plain data
    return converted


def _to_plain(v: Any, where: str, converted: List[str]) -> Any:
    if _is_numpy_rng_state(v):
        converted.append(where)
        return _numpy_rng_as_data(v)
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "biufc":
            raise CheckpointError(f"{where}: a numpy array of {v.dtype} is not numbers")
        converted.append(where)
        return torch.from_numpy(np.ascontiguousarray(v))
    if isinstance(v, dict):
        return {k: _to_plain(x, f"{where}.{k}" if where else str(k), converted) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        items = [_to_plain(x, f"{where}[{i}]", converted) for i, x in enumerate(v)]
        return items if isinstance(v, list) else tuple(items)
    return v


def _is_numpy_rng_state(v: Any) -> bool:
    return (isinstance(v, tuple) and len(v) == 5 and v[0] == "MT19937"
            and isinstance(v[1], np.ndarray) and v[1].shape == (624,))
