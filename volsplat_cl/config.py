"""Typed restore of a config tree: nested dataclasses rebuilt from the plain data
(``dataclasses.asdict``) a checkpoint stores, by their field types.

- A key the dict lacks takes the dataclass default, so checkpoints written before a field was
  added keep loading.
- A key the dataclass no longer has is dropped when it is a known legacy key
  (:data:`LEGACY_KEYS`), else refused: a :class:`ConfigError` naming the key's path.
- A value of the wrong type is refused the same way; nothing is coerced except int -> float,
  list -> tuple and the elements of containers.

Each dataclass is built through its constructor, so its ``__post_init__`` checks still run.

:func:`apply_overrides` sets dotted fields from text (``--model-overrides`` of training, and of
evaluation where the weights do not change shape).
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


def apply_overrides(config, text: str) -> None:
    """Set dotted fields of a (nested) dataclass config from "a.b=value,c=value" (the ablation
    switch); each value is parsed as the type of the field's current value, a tuple's as
    colon-separated elements of its first element's type (floats for an empty one)."""
    touched = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        path, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--model-overrides: expected field=value, got {item!r}")
        *parents, name = path.strip().split(".")
        node = config
        for part in parents:
            node = getattr(node, part, None)
        if node is None or not dataclasses.is_dataclass(node) or not hasattr(node, name):
            raise ValueError(f"--model-overrides: the model config has no field {path!r}")
        current = getattr(node, name)
        v = value.strip()
        if isinstance(current, bool):
            if v.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"--model-overrides: {path} takes true or false, got {v!r}")
            parsed = v.lower() in ("true", "1")
        elif isinstance(current, (int, float)):
            try:
                parsed = type(current)(v)
            except ValueError:
                raise ValueError(f"--model-overrides: {path} takes a {type(current).__name__}, "
                                 f"got {v!r}") from None
        elif isinstance(current, str):
            parsed = v
        elif isinstance(current, tuple):
            kind = type(current[0]) if current else float
            try:
                parsed = tuple(kind(x) for x in v.split(":")) if v else ()
            except ValueError:
                raise ValueError(f"--model-overrides: {path} takes {kind.__name__}s separated by "
                                 f"':', got {v!r}") from None
        else:
            raise ValueError(f"--model-overrides: {path} is not a number, bool, string or tuple "
                             "field")
        setattr(node, name, parsed)
        touched.append(node)
    for node in touched:  # the combination must still be a valid config
        check = getattr(node, "__post_init__", None)
        if check is not None:
            try:
                check()
            except ValueError as e:
                raise ValueError(f"--model-overrides: {e}") from None
