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


def _command_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(vio.commands.__path__) if not m.name.startswith("_"))


def _build(modules: list[str]) -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = argparse.ArgumentParser(prog="vio", description="Stereo visual-inertial SLAM and evaluation.")
    parser.add_argument("--version", action="version", version=f"vio {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="only errors on stderr")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(f"vio.commands.{name}").add_parser(sub)
    return parser, sub


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (each command module is imported; they import heavy libraries in run())."""
    return _build(_command_modules())[0]


def _parser_for(argv: list[str]) -> argparse.ArgumentParser:
    """Only the named command's module when the command is known, else (help, typo, none) every command."""
    words = [a for a in argv if not a.startswith("-")]
    if words and words[0].replace("-", "_") in _command_modules():
        parser, sub = _build([words[0].replace("-", "_")])
        if words[0] in sub.choices:
            return parser
    return build_parser()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser_for(argv).parse_args(argv)
    # The root logger passes INFO on (a run's run.log keeps it); -q quietens only the console.
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.ERROR if args.quiet else logging.INFO)
    console.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=[console])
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
