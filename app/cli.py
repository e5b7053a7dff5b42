"""``kneetrack`` command-line entry point.

Each subcommand lives in ``app/commands/<name>.py`` and provides
``add_parser(subparsers)`` (registering itself with ``set_defaults(func=run)``)
and ``run(args) -> int``. Bad input (``core.errors.InputError``) prints one
line on stderr and exits 2; ``--debug`` shows the traceback. Warnings (e.g. an
Autoscoper cfg's assumed frame rate) print as one line on stderr each.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

from core.errors import InputError
from core.threads import limit_blas_threads

#: Subcommands in the order ``--help`` lists them.
COMMANDS = ["demo", "phantom", "info", "track", "evaluate", "kinematics", "autoscoper", "gui"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kneetrack",
        description="3D knee kinematics from X-ray fluoroscopy by 2D/3D registration.")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"app.commands.{name}":
                raise
            continue
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    limit_blas_threads()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    def one_line_warning(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().splitlines()
        print(f"kneetrack {args.command}: warning: {text[0] if text else category.__name__}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = one_line_warning
            return int(args.func(args) or 0)
    except InputError as exc:
        if args.debug:
            raise
        print(f"kneetrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"kneetrack {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `kneetrack info T | head`: the reader left, not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except Exception as exc:  # last resort: one line, never a raw traceback
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"kneetrack {args.command}: internal error: {type(exc).__name__}: {msg} "
              f"(run with --debug for details)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
