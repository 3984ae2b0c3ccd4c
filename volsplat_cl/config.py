"""Typed restore of a config tree: nested dataclasses rebuilt from the plain data
(``dataclasses.asdict``) a checkpoint stores, by their field types.

- A key the dict lacks takes the dataclass default, so checkpoints written before a field was
  added keep loading.
- A key the dataclass no longer has is dropped when it is a known legacy key
  (:data:`LEGACY_KEYS`), else refused: a :class:`ConfigError` naming the key's path.
- A value of the wrong type is refused the same way; nothing is coerced except int -> float,
  list -> tuple and the elements of containers.

Each dataclass is built through its constructor, so its ``__post_init__`` checks still run.
"""
from __future__ import annotations

import collections.abc
import dataclasses
import typing
from typing import Any, Dict, Mapping, Type, TypeVar

from .arguments import short_repr

T = TypeVar("T")

# Keys that earlier versions stored and that no config has any more, with why they went.
LEGACY_KEYS: Dict[str, str] = {
    "backend": "the kernel backend is chosen where a process starts, not stored in configs",
}


class ConfigError(ValueError):
    """A stored config that does not fit the dataclass tree; the message names the key."""


def restore(cls: Type[T], data: Any, where: str = "config") -> T:
    """``cls`` (a dataclass) rebuilt from ``data`` (a mapping of plain values); ``where`` names
    the stored tree in messages (e.g. ``"ckpt.pt: model_config"``)."""
    return _restore(cls, data, where)


def _restore(tp: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(tp):
        return _restore_dataclass(tp, value, where)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _restore(arm, value, where)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0] if len(errors) == 1 else _mismatch(tp, value, where)
    if origin in (tuple, list, collections.abc.Sequence) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise _mismatch(tp, value, where)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_restore(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        elem = args[0] if args else Any
        items = [_restore(elem, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if origin is list or tp is list else tuple(items)
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise _mismatch(tp, value, where)
        kt, vt = args if args else (Any, Any)
        return {_restore(kt, k, f"{where} key"): _restore(vt, v, f"{where}[{short_repr(k)}]")
                for k, v in value.items()}
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _mismatch(tp, value, where)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _mismatch(tp, value, where)
    if tp in (bool, str):
        if type(value) is tp:
            return value
        raise _mismatch(tp, value, where)
    raise ConfigError(f"{where}: field type {tp!r} has no typed restore")


def _restore_dataclass(cls: type, value: Any, where: str) -> Any:
    if not isinstance(value, Mapping):
        raise _mismatch(cls, value, where)
    hints = _field_types(cls)
    kwargs = {}
    for key, v in value.items():
        if not isinstance(key, str):
            raise ConfigError(f"{where}: keys must be strings, got {short_repr(key)}")
        if key not in hints:
            if key in LEGACY_KEYS:
                continue
            raise ConfigError(f"{where}.{key}: {cls.__name__} has no field {key!r}")
        kwargs[key] = _restore(hints[key], v, f"{where}.{key}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:  # the dataclass's own checks (__post_init__)
        raise ConfigError(f"{where}: {exc}") from None


def _field_types(cls: type) -> Dict[str, Any]:
    # Modules use `from __future__ import annotations`: resolve the strings in their globals.
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _mismatch(tp: Any, value: Any, where: str) -> ConfigError:
    return ConfigError(f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {short_repr(value)}")


def _type_name(tp: Any) -> str:
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")


__all__ = ["ConfigError", "LEGACY_KEYS", "restore"]
