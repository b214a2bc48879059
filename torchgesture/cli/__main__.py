"""The ``torchgesture`` command: one subcommand per module of :mod:`torchgesture.cli`.

Each subcommand module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args)``;
modules import their heavy dependencies inside ``run`` so ``--help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import TorchGestureError

#: Subcommand modules, in the order ``--help`` lists them.
SUBCOMMANDS = ["info", "make_corpus", "retrieve", "render", "train_dbn", "train_generator", "synthesize", "analyze", "few_examples", "demo"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchgesture",
        description="Retrieve prototypical gestures from motion capture with a few examples, relate them "
        "to discourse functions, synthesize them from speech, and render previews.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in SUBCOMMANDS:
        module = importlib.import_module(f"{__package__}.{module_name}")
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except TorchGestureError as err:
        print(f"torchgesture {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
