"""Small helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import sys

from ..io import check_output_path as check_writable  # noqa: F401  (the CLI's name for it)


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


def print_table(rows: list[tuple[str, object]], title: str | None = None) -> None:
    """A two-column key/value table on stdout."""
    if title:
        print(title)
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        if isinstance(v, float):
            v = f"{v:.4g}"
        print(f"  {k:<{width}}  {v}")


def add_vlnce_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vlnce", metavar="DIR", default=None,
                   help="VLN-CE data folder (default: $BITNAV_DATA, else ../shared/data/r2r_vlnce_v1-3)")


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {v}")
    return v


def stored_config(run_dir: str, section: str, given: dict, may_change: set, conflicting: bool) -> dict:
    """The configuration stored in ``RUN_DIR/config.json`` for ``--resume``, updated with the
    few options that may change when a run continues (``given``, a dict of flag values)."""
    import json
    from pathlib import Path

    from ..errors import InputError

    stored = Path(run_dir) / "config.json"
    if not stored.exists():
        raise InputError(f"{run_dir}: not a run folder (no config.json)")
    if conflicting or set(given) - may_change:
        raise InputError(f"--resume continues the stored configuration; only "
                         f"{', '.join('--' + k.replace('_', '-') for k in sorted(may_change - {'progress'}))} may change")
    d = json.loads(stored.read_text())[section]
    d.update(given)
    return d
