"""The ``lbdu`` console command.

Each subcommand lives in its own module ``lbdu_gtsam.cli.<name>`` exposing
``add_parser(subparsers)``, which registers arguments and sets ``func``. Heavy
imports (torch, gtsam) stay inside the command functions so ``lbdu --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from lbdu_gtsam.errors import DataError

# Order is the order shown in ``lbdu --help``.
COMMANDS = ["demo", "info", "convert", "eval", "simulate", "features", "train", "integrate", "run", "diagnose", "experiment", "report", "bench"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lbdu", description="Learned IMU bias dynamics and uncertainty for VIO: train the "
        "models, run the MSCKF or the GTSAM smoother, evaluate. Start with `lbdu demo`.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"lbdu_gtsam.cli.{name.replace('-', '_')}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from lbdu_gtsam.threads import configure_threads

    configure_threads()
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DataError as e:
        # Bad input is the user's to fix: a one-line message, never a traceback.
        print(f"lbdu {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `lbdu ... | head` closed the pipe: not an error worth a traceback. Point
        # stdout at devnull so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(f"lbdu {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
