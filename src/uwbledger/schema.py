"""A small declarative checker for configuration files (scenario and mapping TOML).

Each field is a checker ``(value, where) -> value``; :func:`table` checks a TOML
table against its fields, rejects unknown keys naming the nearest known one
(``difflib``), and returns the checked values. Types are strict: a bool is not an
integer, a float is not an integer (``k = 3.7`` is refused, not truncated), a string
is not a list (``always_active = "12"``), NaN and infinities are never numbers.

Hand-written (about a hundred lines) rather than a schema library: the project's
runtime dependencies carry none, and the messages must read as one line naming the
field, its value and the rule (``roles.k: must be an integer, got 3.7``).
"""

from __future__ import annotations

import difflib
import math
import re
from typing import Any, Callable, Mapping

from uwbledger.errors import SAFE_NAME_PATTERN, UwbledgerError, is_safe_name

Check = Callable[[Any, str], Any]


class SchemaError(UwbledgerError, ValueError):
    """A configuration value breaks its rule; the message names the field."""


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def integer(lo: int, hi: int) -> Check:
    """An integer (not a bool, not a float) in ``[lo, hi]``."""
    def check(value: Any, where: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{where}: must be an integer, got {_shown(value)}")
        if not lo <= value <= hi:
            raise SchemaError(f"{where}: {value} is outside [{lo}, {hi}]")
        return value
    return check


def number(lo: float, hi: float, *, lo_open: bool = False) -> Check:
    """A finite number (int or float, not a bool) in ``[lo, hi]`` (``(lo, hi]`` if ``lo_open``)."""
    def check(value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise SchemaError(f"{where}: must be a finite number, got {_shown(value)}")
        if not (lo < value if lo_open else lo <= value) or not value <= hi:
            raise SchemaError(f"{where}: {value!r} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return float(value)
    return check


def text(max_len: int = 10_000, pattern: str | None = None) -> Check:
    """A string of at most ``max_len`` characters, matching ``pattern`` in full if given."""
    compiled = re.compile(pattern) if pattern else None

    def check(value: Any, where: str) -> str:
        if not isinstance(value, str):
            raise SchemaError(f"{where}: must be a string, got {_shown(value)}")
        if len(value) > max_len:
            raise SchemaError(f"{where}: longer than {max_len} characters")
        if compiled is not None and not compiled.fullmatch(value):
            raise SchemaError(f"{where}: {_shown(value)} does not match {pattern}")
        return value
    return check


def name() -> Check:
    """A safe identifier (:data:`uwbledger.errors.SAFE_NAME_PATTERN`): used as a path component."""
    def check(value: Any, where: str) -> str:
        if not is_safe_name(value):
            raise SchemaError(f"{where}: {_shown(value)} is not a safe name (pattern {SAFE_NAME_PATTERN}: letters, "
                              f"digits, '.', '_', '-', starting with a letter or digit)")
        return value
    return check


def boolean() -> Check:
    def check(value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            raise SchemaError(f"{where}: must be true or false, got {_shown(value)}")
        return value
    return check


def array(item: Check, min_len: int = 0, max_len: int = 100_000) -> Check:
    """A list of ``min_len`` .. ``max_len`` items, each checked by ``item``; returns a tuple."""
    def check(value: Any, where: str) -> tuple:
        if not isinstance(value, list):
            raise SchemaError(f"{where}: must be a list, got {_shown(value)}")
        if not min_len <= len(value) <= max_len:
            want = str(min_len) if min_len == max_len else f"{min_len} to {max_len}"
            raise SchemaError(f"{where}: must have {want} entries, got {len(value)}")
        return tuple(item(v, f"{where}[{i}]") for i, v in enumerate(value))
    return check


def table(fields: Mapping[str, Check], required: tuple[str, ...] = ()) -> Check:
    """A TOML table with only the keys of ``fields`` (``required`` ones present); returns a dict
    of the keys given, checked. An unknown key is refused with the nearest known one suggested."""
    def check(value: Any, where: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise SchemaError(f"{where}: must be a table, got {_shown(value)}")
        for key in value:
            if key not in fields:
                near = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.6)
                hint = f"; did you mean {near[0]!r}?" if near else f"; known: {', '.join(sorted(fields))}"
                raise SchemaError(f"{_join(where, str(key))}: unknown key{hint}")
        for key in required:
            if key not in value:
                raise SchemaError(f"{_join(where, key)}: missing (required)")
        return {key: fields[key](v, _join(where, key)) for key, v in value.items()}
    return check


def _join(where: str, key: str) -> str:
    shown = key if _PLAIN_KEY.fullmatch(key) else repr(key)  # a key with a newline stays on one line
    return f"{where}.{shown}" if where else shown


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def literal(*values: str) -> Check:
    """One of the given strings."""
    def check(value: Any, where: str) -> str:
        if not isinstance(value, str) or value not in values:
            raise SchemaError(f"{where}: must be one of {', '.join(map(repr, values))}, got {_shown(value)}")
        return value
    return check


def either(first: Check, second: Check) -> Check:
    """``first`` or, if it refuses, ``second`` (the message names both rules)."""
    def check(value: Any, where: str) -> Any:
        try:
            return first(value, where)
        except SchemaError as one:
            try:
                return second(value, where)
            except SchemaError as two:
                raise SchemaError(f"{one} (or {str(two).split(': ', 1)[-1]})") from None
    return check
