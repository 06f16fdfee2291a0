"""Reading user trajectories: a group file (.parquet) or JSON lines with an ``actions`` list."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..features.actions import parse_record_actions


def read_jsonl_trajectories(path: str | os.PathLike) -> list[np.ndarray]:
    """One JSON object per line with an ``actions`` list (ids or names). Blank lines are
    skipped; a bad line is reported with its number."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    out = []
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if line.strip():
                    out.append(_record_actions(line, f"{path}:{n}"))
    except UnicodeDecodeError:  # raised while reading, ahead of the line it is in
        raise InputError(f"{path}: not UTF-8 text (expected JSON lines)") from None
    if not out:
        raise InputError(f"{path}: no trajectories in the file")
    return out


def _record_actions(line: str, where: str) -> np.ndarray:
    """The actions of one JSON line; errors name ``where`` (file and line number)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not valid JSON ({e.msg})") from None
    except (ValueError, RecursionError) as e:  # an integer of thousands of digits, deep nesting
        raise InputError(f"{where}: not usable JSON ({type(e).__name__})") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("actions"), list):
        raise InputError(f"{where}: expected an object with an 'actions' list")
    return parse_record_actions(rec["actions"], where)


def read_trajectories(path: str | os.PathLike) -> list[np.ndarray]:
    """Trajectories from a group file (``.parquet``) or a JSON-lines file, in file order."""
    path = Path(path)
    if path.suffix == ".parquet":
        from .groups import read_groups
        return read_groups(path).actions
    return read_jsonl_trajectories(path)
