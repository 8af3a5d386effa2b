"""Strict TOML tables -> frozen dataclasses: the one loader behind render jobs (dataprep.jobs.spec)
and model configs (model.config).

A table's keys must be fields of its dataclass (a nested dataclass is a nested table); a value must
have its field's type: an int needs a TOML integer (not 4.0, not true), a float takes an integer or
a finite float, a str a string, a bool true or false; a fixed-length tuple takes a list of that
many values (a 2-tuple also one value x, meaning [x, x]); a tuple of any length takes a list of at
least one value, or one value meaning [x]. A refusal is a TableError naming the key; each caller
raises it as its own error (JobError, ConfigError), with the file and its own way to write a key.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Callable


class TableError(ValueError):
    """``key``: the path to the offending key, () for the file itself; ``is_table``: the key names
    a table (a section); ``reason``: what is wrong."""

    def __init__(self, key: tuple[str, ...], reason: str, is_table: bool = False):
        self.key, self.reason, self.is_table = key, reason, is_table
        super().__init__(f"{'.'.join(key) or 'file'}: {reason}")


def read_toml(path: Path | str) -> dict:
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as error:
        raise TableError((), f"cannot read ({error.strerror})") from error
    except tomllib.TOMLDecodeError as error:
        raise TableError((), f"not valid TOML ({error})") from error


def convert(key: tuple[str, ...], kind, value):
    """One TOML value -> the field's type, or TableError."""
    if kind is bool:
        if not isinstance(value, bool):
            raise TableError(key, f"expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TableError(key, f"expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TableError(key, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise TableError(key, f"must be a finite number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise TableError(key, f"expected a string, got {value!r}")
        return value
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is tuple:
        items = list(value) if isinstance(value, (list, tuple)) else [value]
        if args[-1] is Ellipsis:
            converted = tuple(convert(key, args[0], v) for v in items)
            if not converted:
                raise TableError(key, "expected at least one value")
            return converted
        if len(items) == 1 and len(args) == 2:  # a single number stands for [x, x]
            items = items * 2
        if len(items) != len(args):
            raise TableError(key, f"expected {len(args)} values, got {value!r}")
        return tuple(convert(key, a, v) for a, v in zip(args, items))
    raise TypeError(f"unsupported field type {kind!r}")


def fill(cls, values, base=None, key: tuple[str, ...] = (),
         check: Callable[[tuple[str, ...], object, object], None] | None = None):
    """``base`` (default ``cls()``) with the keys of the table ``values`` replaced, converted and
    checked. ``check(key, value, raw)`` sees every converted value and the TOML value it came from (ranges, choices: the caller's
    rules); a nested dataclass with a ``validate()`` method is validated once filled, its
    ValueError becoming the table's TableError. An unknown key lists the known ones: the fields in
    their declared order at the top (sections and keys), sorted inside a table."""
    if not isinstance(values, dict):
        raise TableError(key, "expected a table", is_table=True)
    hints = typing.get_type_hints(cls)
    base = cls() if base is None else base
    changes = {}
    for name, value in values.items():
        where = (*key, name)
        if name not in hints:
            known = ", ".join(hints) if not key else ", ".join(sorted(hints))
            what = "section or key" if not key and any(map(dataclasses.is_dataclass, hints.values())) else "key"
            raise TableError(where, f"unknown {what} (known: {known})")
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            changes[name] = fill(kind, value, getattr(base, name), where, check)
        else:
            changes[name] = convert(where, kind, value)
            if check is not None:
                check(where, changes[name], value)
    try:
        filled = dataclasses.replace(base, **changes)
        if key and hasattr(filled, "validate"):
            filled.validate()
    except ValueError as error:
        if not key:
            raise
        raise TableError(key, str(error), is_table=True) from error
    return filled
