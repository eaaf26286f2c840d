"""Typed, validated, frozen configuration records.

A configuration is a frozen dataclass deriving from `Conf` whose fields are declared with
`option(default, help, ...)`. `Conf.from_dict` builds one from plain keys (a CLI, a JSON file, a
benchmark's overrides) and refuses, once and with one line, an unknown key (naming the valid
ones), a value of the wrong type, a choice that is not offered or a number out of range. Nested
records (a field typed as another `Conf`) take a dict of their own keys.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, TypeVar

from mapdb.errors import InputError

C = TypeVar("C", bound="Conf")


def option(default: Any, help: str, *, choices: Optional[Sequence[Any]] = None,
           min: Optional[float] = None, max: Optional[float] = None,
           min_open: bool = False, max_open: bool = False) -> Any:
    """A configuration field: its default, a one-line help, and what values it accepts
    (`choices`, or a numeric range [min, max], open at an end with min_open / max_open)."""
    return dataclasses.field(default=default, metadata=dict(
        help=help, choices=tuple(choices) if choices is not None else None, min=min, max=max,
        min_open=min_open, max_open=max_open))


def _range_text(meta: dict) -> str:
    lo, hi = meta["min"], meta["max"]
    parts = []
    if lo is not None:
        parts.append(f"{'>' if meta['min_open'] else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if meta['max_open'] else '<='} {hi:g}")
    return " and ".join(parts)


def _in_range(v: float, meta: dict) -> bool:
    lo, hi = meta["min"], meta["max"]
    if not math.isfinite(v):
        return False
    if lo is not None and (v <= lo if meta["min_open"] else v < lo):
        return False
    return not (hi is not None and (v >= hi if meta["max_open"] else v > hi))


class Conf:
    """Base of frozen configuration dataclasses (see the module docstring)."""

    _name = "conf"  # how error messages name this record, e.g. 'query conf'

    @classmethod
    def from_dict(cls: type[C], values: Optional[Mapping[str, Any]] = None) -> C:
        values = dict(values or {})
        known = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise InputError(f"{cls._name}: unknown key(s) {', '.join(map(repr, unknown))}; "
                             f"valid keys: {', '.join(known)}")
        hints = typing.get_type_hints(cls)
        out = {k: _coerce(cls._name, k, v, hints[k], known[k].metadata) for k, v in values.items()}
        return cls(**out)

    @classmethod
    def coerce(cls: type[C], value: Any) -> C:
        """An instance as it is, a mapping validated, None the defaults."""
        return value if isinstance(value, cls) else cls.from_dict(value)

    def replace(self: C, **changes: Any) -> C:
        """A copy with `changes`, validated like `from_dict`."""
        return self.from_dict({**self.to_dict(shallow=True), **changes})

    def to_dict(self, shallow: bool = False) -> dict:
        """Plain values (nested records as dicts unless shallow; paths as strings)."""
        out = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, Conf) and not shallow:
                v = v.to_dict()
            elif isinstance(v, Path):
                v = str(v)
            out[f.name] = v
        return out

    @classmethod
    def describe(cls) -> list[tuple[str, Any, str]]:
        """(key, default, help) of every field, for docs and --help texts."""
        return [(f.name, f.default, f.metadata.get("help", ""))
                for f in dataclasses.fields(cls)]  # type: ignore[arg-type]


def _coerce(where: str, key: str, value: Any, typ: Any, meta: Mapping) -> Any:
    """`value` as the field's type, or one InputError naming the key and what it accepts."""
    args = typing.get_args(typ)
    if typing.get_origin(typ) is typing.Union and type(None) in args:
        if value is None:
            return None
        typ = next(a for a in args if a is not type(None))

    def bad(what: str) -> InputError:
        return InputError(f"{where}: {key} must be {what}, got {value!r}")

    if isinstance(typ, type) and issubclass(typ, Conf):
        if isinstance(value, typ):
            return value
        if not isinstance(value, Mapping):
            raise bad(f"a mapping of {typ._name} keys")
        return typ.from_dict(value)
    if typing.get_origin(typ) is tuple:  # tuple[float, ...]: a non-empty list of numbers
        item = typing.get_args(typ)[0]
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence) \
                or not value:
            raise bad("a non-empty list of numbers")
        return tuple(_coerce(where, key, v, item, meta) for v in value)
    if typ is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if typ is Path:
        if not isinstance(value, (str, Path)) or not str(value):
            raise bad("a file path")
        return Path(value)
    if typ in (int, float):
        ok = isinstance(value, int) if typ is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok:
            raise bad("an integer" if typ is int else "a number")
        value = typ(value)
        if (meta.get("min") is not None or meta.get("max") is not None) and \
                not _in_range(value, dict(meta)):
            raise bad(f"{'an integer' if typ is int else 'a number'} {_range_text(dict(meta))}")
    elif typ is str and not isinstance(value, str):
        raise bad("text")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise bad("one of " + ", ".join(map(repr, choices)))
    return value
