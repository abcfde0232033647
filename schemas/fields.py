"""Reading TOML configuration tables field by field, with errors that name the field.

One reader for every configuration file (the geometry, the device, the stack): each loader
builds typed structs from it, and a bad value is a `FieldError` naming the dotted field,
e.g. `device config field 'motors.baudrate': expected a finite integer, got 'fast'`.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np


class FieldError(ValueError):
    """A configuration value that cannot be used; `field` is its dotted name."""

    kind = "config"

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{self.kind} field '{field_name}': {message}")
        self.field = field_name
        self.message = message


def parse_toml(text: str, error: type[FieldError]) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error("<file>", f"not valid TOML: {exc}") from None


class Fields:
    """Typed getters over one table; `prefix` is the table's dotted name ('' at the top)."""

    def __init__(self, table: Any, prefix: str, error: type[FieldError]) -> None:
        if not isinstance(table, dict):
            raise error(prefix.rstrip(".") or "<file>", "expected a table")
        self.table, self.prefix, self.error = table, prefix, error

    def fail(self, key: str, message: str) -> FieldError:
        return self.error(self.prefix + key, message)

    def sub(self, key: str, default: dict | None = None) -> Fields:
        if key not in self.table and default is not None:
            return Fields(default, f"{self.prefix}{key}.", self.error)
        return Fields(self.get(key), f"{self.prefix}{key}.", self.error)

    def get(self, key: str, default: Any = ...) -> Any:
        if key not in self.table:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        return self.table[key]

    def number(
        self,
        key: str,
        lo: float | None = None,
        hi: float | None = None,
        *,
        integer: bool = False,
        default: float | None = None,
    ) -> float:
        """A finite number (an integer if asked) with lo < value < hi."""
        raw = self.get(key, default if default is not None else ...)
        kind = "integer" if integer else "number"
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or (integer and not isinstance(raw, int)):
            raise self.fail(key, f"expected a finite {kind}, got {raw!r}")
        if not math.isfinite(raw):
            raise self.fail(key, f"expected a finite {kind}, got {raw!r}")
        if lo is not None and raw <= lo:
            raise self.fail(key, f"must be > {lo}, got {raw}")
        if hi is not None and raw >= hi:
            raise self.fail(key, f"must be < {hi}, got {raw}")
        return raw

    def integer(self, key: str, lo: int | None = None, hi: int | None = None, default: int | None = None) -> int:
        return int(self.number(key, lo, hi, integer=True, default=default))

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        raw = self.get(key, default if default is not None else ...)
        if not isinstance(raw, str):
            raise self.fail(key, f"expected a string, got {raw!r}")
        if choices is not None and raw not in choices:
            raise self.fail(key, f"must be one of {', '.join(choices)}, got {raw!r}")
        return raw

    def boolean(self, key: str, default: bool | None = None) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"must be true or false, got {v!r}")
        return v

    def strings(self, key: str, default: list[str] | None = None) -> tuple[str, ...]:
        raw = self.get(key, default if default is not None else ...)
        if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
            raise self.fail(key, f"expected a list of strings, got {raw!r}")
        return tuple(raw)

    def array(
        self, key: str, shape: tuple[int, ...], what: str, lo: float | None = None, hi: float | None = None
    ) -> np.ndarray:
        """A finite float array of the given shape, values in (lo, hi)."""
        raw = self.get(key)
        try:
            arr = np.asarray(raw, dtype=float)
        except (TypeError, ValueError) as exc:
            raise self.fail(key, f"not a list of numbers ({exc})") from None
        if arr.shape != shape:
            raise self.fail(key, f"expected {what}, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(key, "contains a non-finite number")
        if lo is not None and np.any(arr <= lo):
            raise self.fail(key, f"values must be > {lo}")
        if hi is not None and np.any(arr >= hi):
            raise self.fail(key, f"values must be < {hi}")
        return arr

    def interval(self, key: str) -> tuple[float, float]:
        raw = self.get(key)
        if not isinstance(raw, list) or len(raw) != 2:
            raise self.fail(key, "expected [lower, upper]")
        try:
            lo, hi = (float(x) for x in raw)
        except (TypeError, ValueError):
            raise self.fail(key, f"expected two numbers, got {raw}") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
            raise self.fail(key, f"need finite lower < upper, got {raw}")
        return lo, hi
