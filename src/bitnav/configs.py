"""Helpers shared by the per-stage config dataclasses."""

from __future__ import annotations

from dataclasses import fields

from .errors import InputError


def from_known_keys(cls, d: dict, what: str):
    """``cls(**d)``, refusing keys that are not fields of ``cls`` with a one-line error."""
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise InputError(f"unknown {what} option(s): {', '.join(sorted(unknown))}")
    return cls(**d)
