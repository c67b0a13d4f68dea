"""``vio config``: print the full effective configuration (defaults, or a file's overrides)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="print the effective configuration as YAML")
    p.add_argument("--config", metavar="FILE", help="YAML overrides to apply")
    p.add_argument("--dump", action="store_true", help="print every key (the default action)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.config import dump_config, load_config

    print(dump_config(load_config(args.config)), end="")
    return 0
