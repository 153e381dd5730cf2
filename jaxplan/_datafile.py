"""Reading and validating the human-editable TOML data files (robot descriptions, scenes)."""

import difflib
import math
import tomllib
from pathlib import Path

import numpy as onp


class DataFileError(ValueError):
    """A data file is missing a field, or a field has a wrong type, shape or value."""


MAX_MAGNITUDE = 1e5
"""Largest |value| of any number in a data file unless a field says otherwise (100 m in mm)."""


def read_toml(path: Path) -> dict:
    """Parse a TOML file; a missing file, a directory, bad UTF-8 and syntax errors name the file."""
    path = Path(path)
    if path.is_dir():
        raise DataFileError(f"{path}: is a directory; expected a TOML file")
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise DataFileError(f"{path}: not valid TOML: {err}") from err
    except UnicodeDecodeError as err:
        raise DataFileError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    except OSError as err:
        raise DataFileError(f"{path}: cannot be read ({err.strerror})") from err


def _has_bool(value) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and any(_has_bool(v) for v in value)


class Fields:
    """Typed access to a TOML table; every error names the file, the dotted field and the value."""

    def __init__(self, table: dict, path: Path, prefix: str = ""):
        self.table, self.path, self.prefix = table, Path(path), prefix
        self.used, self.asked, self.children = set(), set(), []

    def finish(self, optional=()):
        """Refuse keys that were never read (here and in every sub-table read), naming the nearest
        known key; `optional` lists keys that may be present without being read."""
        known = self.used | self.asked | set(optional)
        for key in self.table:
            if key not in known:
                near = difflib.get_close_matches(key, sorted(known), n=1)
                hint = f"; did you mean '{self._name(near[0])}'?" if near else ""
                raise DataFileError(f"{self.path}: unknown field '{self._name(key)}'{hint} "
                                    f"(known here: {sorted(known)})")
        for child in self.children:
            child.finish()

    def _name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, value, expected: str):
        raise DataFileError(
            f"{self.path}: field '{self._name(key)}' = {value!r}: expected {expected}"
        )

    def has(self, key: str) -> bool:
        """Whether the optional field `key` is there (it counts as a known field either way)."""
        self.asked.add(key)
        return key in self.table

    def raw(self, key: str):
        if key not in self.table:
            raise DataFileError(f"{self.path}: missing field '{self._name(key)}'")
        self.used.add(key)
        return self.table[key]

    def sub(self, key: str) -> "Fields":
        value = self.raw(key)
        if not isinstance(value, dict):
            self.fail(key, value, "a table")
        child = Fields(value, self.path, f"{self._name(key)}.")
        self.children.append(child)
        return child

    def subs(self, key: str, nonempty: bool = False) -> list["Fields"]:
        """An array of tables, e.g. `[[objects]]`."""
        value = self.raw(key)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, value, "an array of tables")
        if nonempty and not value:
            self.fail(key, value, "at least one table")
        out = [Fields(v, self.path, f"{self._name(key)}[{i}].") for i, v in enumerate(value)]
        self.children += out
        return out

    def string(self, key: str, choices=None) -> str:
        value = self.raw(key)
        if not isinstance(value, str) or not value:
            self.fail(key, value, "a non-empty string")
        if choices is not None and value not in choices:
            self.fail(key, value, f"one of {sorted(choices)}")
        return value

    def integer(self, key: str, low=None, high=None) -> int:
        value = self.raw(key)
        if not isinstance(value, int) or isinstance(value, bool):
            self.fail(key, value, "an integer")
        if (low is not None and value < low) or (high is not None and value > high):
            self.fail(key, value, f"an integer in [{low}, {high}]")
        return value

    def number(self, key: str, positive=False, nonnegative=False, bound=MAX_MAGNITUDE) -> float:
        value = self.raw(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            self.fail(key, value, "a number")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, value, "a finite number")
        if abs(value) > bound:
            self.fail(key, value, f"a number of magnitude <= {bound:g}")
        if positive and value <= 0:
            self.fail(key, value, "a number > 0")
        if nonnegative and value < 0:
            self.fail(key, value, "a number >= 0")
        return value

    def array(self, key: str, shape: tuple, positive=False, nonnegative=False,
              bound=MAX_MAGNITUDE) -> onp.ndarray:
        """A numeric array of the given shape (-1 = any length), finite, |entries| <= bound."""
        value = self.raw(key)
        expected = "x".join("N" if s == -1 else str(s) for s in shape)
        if _has_bool(value) or isinstance(value, str):
            self.fail(key, value, f"a {expected} array of numbers (not booleans or text)")
        try:
            arr = onp.asarray(value, dtype=onp.float64)
        except (TypeError, ValueError):
            self.fail(key, value, f"a {expected} array of numbers")
        if arr.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, arr.shape)):
            self.fail(key, value, f"a {expected} array of numbers (got shape {arr.shape})")
        if not onp.all(onp.isfinite(arr)):
            self.fail(key, value, "finite numbers only")
        if onp.any(onp.abs(arr) > bound):
            self.fail(key, value, f"numbers of magnitude <= {bound:g}")
        if positive and onp.any(arr <= 0):
            self.fail(key, value, "numbers > 0")
        if nonnegative and onp.any(arr < 0):
            self.fail(key, value, "numbers >= 0")
        return arr
