"""``bitnav``: the command-line entry point.

Each stage registers its subcommands from its own module; every handler is a thin call
into the library and returns a JSON-serialisable result, so ``main([...])`` can be used
from tests and notebooks.
"""

from __future__ import annotations

import argparse
import logging
import sys

from ..errors import InputError

log = logging.getLogger("bitnav")


def build_parser() -> argparse.ArgumentParser:
    from . import data

    parser = argparse.ArgumentParser(
        prog="bitnav",
        description="BIT-Nav: trajectory memory for vision-language navigation. "
                    "Build contrastive trajectory groups from VLN-CE, train the BITE encoder, "
                    "evaluate retrieval, and bridge the memory into a language model.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    data.register(sub)
    for name in ("train", "evaluate", "ablate", "align", "bench"):
        try:
            mod = __import__(f"bitnav.cli.{name}", fromlist=["register"])
        except ModuleNotFoundError as e:
            if e.name != f"bitnav.cli.{name}":
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None):
    """Run the CLI. Returns the handler's result when called from Python with ``argv``;
    as a console script, exits 0 on success and 2 on bad input (one line on stderr)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        result = args.func(args)
    except InputError as e:
        print(f"bitnav: error: {e}", file=sys.stderr)
        if argv is not None:
            raise SystemExit(2) from None
        return 2
    except KeyboardInterrupt:
        print("bitnav: interrupted", file=sys.stderr)
        return 130
    return result if argv is not None else 0


if __name__ == "__main__":
    sys.exit(main())
