"""Parameter validation shared by every parameter dataclass of the core and the simulator.

A parameter set is refused as a whole, with a message naming the offending key, so that a
Defender node or a scenario file never starts half-configured.

:func:`from_mapping` first checks every given value against its field's annotation (``float``, ``int``,
``bool``, ``str``, ``tuple[...]`` and ``X | None``), so that no ``validate()`` ever compares a string
or a mapping, and no parameter a ``validate()`` forgets can be NaN: every ``float`` parameter is
finite (an "unlimited" one is ``None``), an ``int`` given for a ``float`` is stored as a float.
Every number, float or int, is also at most :data:`MAX_MAGNITUDE` in magnitude.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import fields, is_dataclass, replace
from functools import cache
from typing import Any, TypeVar

MAX_MAGNITUDE = 1e12
"""Largest magnitude of any numeric parameter (SI units): beyond it a value is a typo in this domain
(7 AU, 30 000 years), and below it every square, product or count the code forms stays far from
float overflow and from the 64-bit limits of counts and buffer sizes."""


class ParameterError(ValueError):
    """An invalid parameter: ``key`` is its dotted name (e.g. ``encirclement.k_phi``)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message

    def __reduce__(self) -> tuple[type[ParameterError], tuple[str, str]]:
        # Pickled by its two fields: raised in a campaign's worker process, it reaches the parent intact.
        return (type(self), (self.key, self.message))


def _yaml_hint(value: object) -> str:
    """For a string that Python would read as NaN or infinity (``nan``, ``inf``): how YAML spells them."""
    try:
        number = float(value) if isinstance(value, str) else 0.0
    except ValueError:
        return ""
    return "" if math.isfinite(number) else " (YAML spells NaN and infinity .nan and .inf)"


def _finite(key: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(key, f"must be a number, got {value!r}{_yaml_hint(value)}")
    try:
        number = float(value)
    except OverflowError:  # an int beyond float's range
        number = math.inf
    if not math.isfinite(number):
        raise ParameterError(key, f"must be finite, got {value!r}")
    if abs(number) > MAX_MAGNITUDE:
        raise ParameterError(key, f"must be at most {MAX_MAGNITUDE:g} in magnitude, got {value!r}")
    return number


def require_positive(key: str, value: float) -> None:
    if _finite(key, value) <= 0.0:
        raise ParameterError(key, f"must be > 0, got {value!r}")


def require_non_negative(key: str, value: float) -> None:
    if _finite(key, value) < 0.0:
        raise ParameterError(key, f"must be >= 0, got {value!r}")


def require_range(key: str, value: float, low: float, high: float) -> None:
    """``low <= value <= high``."""
    v = _finite(key, value)
    if not low <= v <= high:
        raise ParameterError(key, f"must be in [{low}, {high}], got {value!r}")


def require_int_at_least(key: str, value: int, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(key, f"must be an integer, got {value!r}")
    _finite(key, value)
    if value < low:
        raise ParameterError(key, f"must be >= {low}, got {value!r}")


def require_bool(key: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ParameterError(key, f"must be true or false, got {value!r}")


def require_all_positive(key: str, values: Iterable[float], length: int) -> None:
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise ParameterError(key, f"must be a list of {length} numbers, got {values!r}")
    items = list(values)
    if len(items) != length:
        raise ParameterError(key, f"must have {length} entries, got {len(items)}")
    for index, item in enumerate(items):
        require_positive(f"{key}[{index}]", item)


T = TypeVar("T")


@cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _typed(key: str, value: Any, hint: Any) -> Any:
    """``value`` checked against the type ``hint`` of its field (ParameterError naming ``key``): floats
    finite (ints accepted, as floats), lists as tuples; a type not listed in the module doc passes."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        options = [arg for arg in args if arg is not type(None)]
        return _typed(key, value, options[0]) if len(options) == 1 else value
    if hint is float:
        return _finite(key, value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(key, f"must be an integer, got {value!r}")
        _finite(key, value)
    elif hint is bool:
        require_bool(key, value)
    elif hint is str:
        if not isinstance(value, str):
            raise ParameterError(key, f"must be a string, got {value!r}")
    elif origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ParameterError(key, f"must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ParameterError(key, f"must have {len(args)} entries, got {len(value)}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_typed(f"{key}[{index}]", item, arg) for index, (item, arg) in pairs)
    return value


def from_mapping(cls: type[T], data: Mapping[str, Any], prefix: str = "", base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data`` over ``base`` (default: ``cls()``), nested dataclasses
    recursed over their own current values, refusing unknown keys and values of the wrong type for
    their field (module doc); then call ``validate()``.

    Lists become tuples so that the result stays hashable and immutable.
    """
    if not isinstance(data, Mapping):
        raise ParameterError(prefix.rstrip(".") or "<root>", f"must be a mapping, got {type(data).__name__}")
    assert is_dataclass(cls)
    known = {f.name: f for f in fields(cls)}
    for name in data:
        if not isinstance(name, str):  # YAML keys may be numbers, null, lists...
            raise ParameterError(f"{prefix}{name!r}", "not a parameter name (a key must be a name)")
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ParameterError(prefix + str(unknown[0]), f"unknown key (known: {', '.join(sorted(known))})")
    default = cls() if base is None else base
    hints = _field_types(cls)
    changes: dict[str, Any] = {}
    for name, value in data.items():
        current = getattr(default, name)
        if is_dataclass(current):
            changes[name] = from_mapping(type(current), value, f"{prefix}{name}.", current)
        else:
            changes[name] = _typed(prefix + name, value, hints[name])
    result = replace(default, **changes)  # type: ignore[type-var]
    validate = getattr(result, "validate", None)
    if validate is not None:
        try:
            validate()
        except ParameterError as error:
            raise ParameterError(prefix + error.key, error.message) from None
    return result


def deep_merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``update`` over ``base``: nested mappings merge, other values (lists too) replace."""
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def dotted_to_nested(overrides: Mapping[str, object]) -> dict[str, Any]:
    """``{"sensors.noise_std": 0}`` → ``{"sensors": {"noise_std": 0}}`` (merged in order)."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        if not isinstance(key, str) or not key or any(not part for part in key.split(".")):
            raise ParameterError(str(key), "override keys must be dotted names like sensors.noise_std")
        node: Any = value
        for part in reversed(key.split(".")):
            node = {part: node}
        nested = deep_merge(nested, node)
    return nested


def flatten_dataclass(instance: Any, prefix: str = "") -> dict[str, Any]:
    """A (nested) dataclass instance as ``{"dotted.name": value}`` (the inverse of
    :func:`dotted_to_nested` + :func:`from_mapping`); tuples stay tuples."""
    flat: dict[str, Any] = {}
    for f in fields(instance):
        value = getattr(instance, f.name)
        if is_dataclass(value):
            flat.update(flatten_dataclass(value, f"{prefix}{f.name}."))
        else:
            flat[f"{prefix}{f.name}"] = value
    return flat
