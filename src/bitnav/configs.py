"""Helpers shared by the per-stage config dataclasses.

The checks here run in each dataclass's ``__post_init__``, so a value from any source
(a flag, a YAML file, a checkpoint's ``config.json``, Python code) is refused by name
with one line before it can reach a loop, an optimiser or a tensor shape.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import fields

from .errors import InputError


def from_known_keys(cls, d: dict, what: str):
    """``cls(**d)``, refusing keys that are not fields of ``cls`` with a one-line error."""
    if not isinstance(d, dict):
        raise InputError(f"{what} options must be a mapping of option: value, got {type(d).__name__}")
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise InputError(f"unknown {what} option(s): {', '.join(sorted(map(str, unknown)))}")
    return cls(**d)


def field_defaults(cls) -> dict:
    """The default of every field of a config dataclass, nested dataclasses as dicts: what a
    run stored before a field existed is taken to have had its default."""
    out = {}
    for f in fields(cls):
        if f.default is not dataclasses.MISSING:
            v = f.default
        elif f.default_factory is not dataclasses.MISSING:
            v = f.default_factory()
        else:
            continue
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


def _range_text(low, high, low_open: bool, high_open: bool) -> str:
    """The allowed range in words: ``>= 1``, ``> 0``, ``in [0, 1]``, ``in (0, 1]``."""
    if high is None:
        return "" if low is None else f" {'>' if low_open else '>='} {low}"
    if low is None:
        return f" {'<' if high_open else '<='} {high}"
    return f" in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def _in_range(v, low, high, low_open: bool, high_open: bool) -> bool:
    if low is not None and (v <= low if low_open else v < low):
        return False
    return high is None or (v < high if high_open else v <= high)


def check_int(what: str, name: str, value, low=None, high=None, optional: bool = False) -> None:
    """Refuse a field that is not a whole number in ``[low, high]``.

    Args:
        what: whose option it is (``training``, ``encoder``...), for the message.
        name: the field's name.
        optional: ``None`` is allowed.
    Raises:
        InputError: one line naming the field, the value and the range. A bool, a float
        or a string such as ``"256"`` is not a whole number.
    """
    if value is None and optional:
        return
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not ok or not _in_range(value, low, high, False, False):
        raise InputError(f"{what} option {name}: expected a whole number{_range_text(low, high, False, False)}"
                         f"{' or null' if optional else ''}, got {value!r}")


def check_float(what: str, name: str, value, low=None, high=None, low_open: bool = False,
                high_open: bool = False, optional: bool = False) -> None:
    """Refuse a field that is not a finite number in the given range (ints count).

    ``low_open``/``high_open`` exclude the bound itself (``low=0, low_open=True``: > 0).
    Raises :class:`InputError` naming the field; NaN and infinities are refused.
    """
    if value is None and optional:
        return
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
          and (isinstance(value, numbers.Integral) or math.isfinite(value)))  # a huge int has no float
    if not ok or not _in_range(value, low, high, low_open, high_open):
        hint = ""
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            hint = " (a string; in YAML write numbers like 1.0e-3 with a dot)"
        raise InputError(f"{what} option {name}: expected a finite number"
                         f"{_range_text(low, high, low_open, high_open)}, got {value!r}{hint}")


def check_type(what: str, name: str, value, kind: type, optional: bool = False) -> None:
    """Refuse a field that is not an instance of ``kind`` (``str``, ``bool``...)."""
    if value is None and optional:
        return
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise InputError(f"{what} option {name}: expected {kind.__name__}{' or null' if optional else ''}, "
                         f"got {value!r}")
