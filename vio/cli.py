"""The ``vio`` command line.

Each subcommand lives in ``vio/commands/<name>.py`` and exposes
``add_parser(subparsers)``, which registers the parser and sets ``func`` to a
``run(args) -> int`` function. Modules are discovered, so adding a command
touches no shared file. Command modules import heavy libraries lazily.

Known errors (:class:`vio.errors.VioError`) are caught here, once: one line on
stderr, exit code 2. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

import vio.commands
from vio import __version__
from vio.errors import VioError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vio", description="Stereo visual-inertial SLAM and evaluation.")
    parser.add_argument("--version", action="version", version=f"vio {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="only errors on stderr")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(vio.commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"vio.commands.{info.name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.ERROR if args.quiet else logging.INFO,
        format="%(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args) or 0)
    except VioError as err:
        print(f"vio {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vio {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
