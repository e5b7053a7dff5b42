"""``kneetrack`` command-line entry point.

Each subcommand lives in ``app/commands/<name>.py`` and provides
``add_parser(subparsers)`` (registering itself with ``set_defaults(func=run)``)
and ``run(args) -> int``. Bad input (``core.errors.InputError``) prints one
line on stderr and exits 2; ``--debug`` shows the traceback. Warnings (e.g. an
Autoscoper cfg's assumed frame rate) print as one line on stderr each.

Exit statuses: 0 success; 1 no command; 2 bad input (one line naming the file
and the problem); 3 internal error (a bug: one line, ``--debug`` for the
traceback); 4 ``track`` finished but lost a bone at some instants (all outputs
written; the line says how many); 130 interrupted by Ctrl-C (SIGINT), 143 by
SIGTERM: what was finished is kept in ``OUT.partial`` (``--resume``), complete
results are never replaced. Library noise (OpenCV, ITK, FFmpeg messages on
stderr) is silenced: their problems reach the user as the one-line error.

Ctrl-C at any moment exits 130 with one line, never a traceback: during
start-up (the imports of this module and of the subcommands, which take 1-3 s,
and argument parsing: nothing is written yet) a handler installed before any
other import, when this module is the program's entry point (the ``kneetrack``
console script, ``python -m app.cli``), ends the process at once; while the
command runs, KeyboardInterrupt is handled as above. Only the interpreter's
own start-up (~0.1 s, before this module is reached) is outside its reach.
"""
from __future__ import annotations

import os
import signal
import sys


def _interrupted_at_startup(signum, frame):  # noqa: ARG001
    """SIGINT / SIGTERM before the command runs (imports, parsing) or after it ended: one line, 128 + signal."""
    try:
        when = "while exiting" if _phase[0] == "exiting" else "during start-up (nothing written)"
        os.write(2, f"kneetrack: interrupted {when}\n".encode())
    finally:
        os._exit(128 + int(signum))


#: 'startup' until the command runs, 'running' while it does, 'exiting' after it.
_phase = ["startup"]


def _entry_point() -> bool:
    """True when this module is the program's entry point (console script or ``python -m app.cli``)."""
    return __name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "") in (
        "kneetrack", "kneetrack.exe", "kneetrack-script.py")


_EARLY_HANDLERS = _entry_point()
if _EARLY_HANDLERS:                   # first of all, before the heavy imports below and in the subcommands
    for _sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(_sig, _interrupted_at_startup)
        except (ValueError, OSError):     # not the main thread: nothing to install
            _EARLY_HANDLERS = False

import argparse  # noqa: E402
import importlib  # noqa: E402
import warnings  # noqa: E402

from core.errors import InputError, RunInterrupted  # noqa: E402
from core.threads import limit_blas_threads  # noqa: E402

#: Subcommands in the order ``--help`` lists them.
COMMANDS = ["demo", "phantom", "info", "track", "batch", "evaluate", "kinematics", "autoscoper", "ssm", "gui"]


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


#: Exit status of a ``track`` run that lost a bone at some instants (all outputs written).
EXIT_LOST = 4


def _quiet_libraries() -> None:
    """Silence the C libraries' own stderr lines (their errors reach us as exceptions)."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_VIDEOIO_DEBUG", "0")
    try:
        import cv2
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except Exception:       # not installed / an older API: nothing to silence
        pass
    try:
        import SimpleITK as sitk
        sitk.ProcessObject_SetGlobalWarningDisplay(False)
    except Exception:
        pass


_signal_seen: list[int] = []


def _on_sigterm(signum, frame):
    _signal_seen.append(signum)
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    _signal_seen.clear()
    _phase[0] = "startup"
    try:
        limit_blas_threads()
        _quiet_libraries()
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:           # called in-process (no early handler): the same one line
        print("kneetrack: interrupted during start-up (nothing written)", file=sys.stderr)
        return 128 + signal.SIGINT
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        _phase[0] = "running"
        signal.signal(signal.SIGINT, signal.default_int_handler)   # KeyboardInterrupt: handled below
        signal.signal(signal.SIGTERM, _on_sigterm)     # like Ctrl-C: keep what is finished, exit 143
    except ValueError:                                 # not the main thread (e.g. called from a test thread)
        pass
    try:
        return _run_command(args)
    finally:
        _phase[0] = "exiting"
        if _EARLY_HANDLERS:             # a Ctrl-C while the interpreter exits: one line, not a traceback
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    signal.signal(sig, _interrupted_at_startup)
                except (ValueError, OSError):
                    pass


def _run_command(args) -> int:
    """Run the parsed subcommand; every outcome is an exit status (module docstring)."""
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
    except RunInterrupted as exc:
        if exc.summary is not None:
            for line in exc.summary.lines():
                print(line)
        print(f"kneetrack {args.command}: {exc}", file=sys.stderr)
        return 128 + (exc.signum or (_signal_seen[-1] if _signal_seen else signal.SIGINT))
    except KeyboardInterrupt:
        print(f"kneetrack {args.command}: interrupted (nothing written)", file=sys.stderr)
        return 128 + (_signal_seen[-1] if _signal_seen else signal.SIGINT)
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
