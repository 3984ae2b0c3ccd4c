"""Input checks shared by the ops: every failure is a ValueError that names the argument, the
expected shape/dtype/range and what was given."""
from __future__ import annotations

from typing import Iterable, Optional, Sequence, Union

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
Dim = Union[int, str, None]  # an int fixes a size; a str names a size that must agree; None: any


def check_tensor(name: str, t, shape: Sequence[Dim], dtypes: Iterable[torch.dtype] = FLOAT_DTYPES,
                 sizes: Optional[dict] = None, finite: bool = False) -> torch.Tensor:
    """Check ``t`` against ``shape`` (ints, named sizes recorded in ``sizes``, or None)."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    dtypes = tuple(dtypes)
    if dtypes and t.dtype not in dtypes:
        raise ValueError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    expected = "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"
    if t.dim() != len(shape):
        raise ValueError(f"{name} must have shape {expected}, got {list(t.shape)}")
    if sizes is None:
        sizes = {}
    for axis, (want, got) in enumerate(zip(shape, t.shape)):
        if want is None:
            continue
        if isinstance(want, str):
            if want in sizes and sizes[want] != got:
                raise ValueError(f"{name} must have shape {expected} with {want}={sizes[want]} "
                                 f"(from an earlier argument), got {list(t.shape)}")
            sizes.setdefault(want, got)
        elif want != got:
            raise ValueError(f"{name} must have shape {expected}, got {list(t.shape)}")
    if finite and t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {int((~torch.isfinite(t)).sum())} "
                         "NaN/inf value(s)")
    return t


def check_positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not (v > 0 and v < float("inf")):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v
