"""``kneetrack gui [TRIAL] [--demo] [--session FILE] [--screenshot FILE]``."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from app.commands.trial_arg import add_cfg_options, cfg_cache_dir, cfg_options, persist_cfg_options
from core.errors import InputError
from core.io.trial import is_cfg_path


def add_parser(sub) -> None:
    p = sub.add_parser("gui", help="open the review and correction window",
                       description="Open the review and correction GUI on a trial.toml, a session file, "
                                   "or the built-in demo phantom.")
    p.add_argument("trial", nargs="?", default=None,
                   help="trial.toml (or its folder), an Autoscoper .cfg, or a session .json")
    p.add_argument("--demo", action="store_true", help="open the built-in demo phantom (the shipped real knee; generated once into the cache)")
    p.add_argument("--init", default=None, metavar="INIT_DIR", help="folder of <bone>.tra initial guesses")
    p.add_argument("--session", default=None, help="session .json to open")
    p.add_argument("--screenshot", default=None, metavar="FILE",
                   help="render the main window, save it as FILE (PNG) and exit")
    p.add_argument("--no-3d", action="store_true", help="do not build the 3D (VTK) view")
    add_cfg_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    trial_path = args.trial
    opts = cfg_options(args)
    if opts:  # the GUI's workers reload the trial by its path: give them the options as a sidecar
        if not trial_path or not is_cfg_path(trial_path):
            raise InputError(f"{trial_path or 'gui'}: --side, --frame-rate, --femur, --tibia and --rescale apply "
                             f"to an Autoscoper .cfg TRIAL only")
        trial_path = str(persist_cfg_options(trial_path, opts, cfg_cache_dir(), hashed=True, force=True))
    if args.screenshot and not os.environ.get("QT_QPA_PLATFORM") and not os.environ.get("DISPLAY"):
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    from qtpy.QtCore import QTimer
    from qtpy.QtWidgets import QApplication

    from app.main_window import MainWindow

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("kneetrack")
    offscreen = (os.environ.get("QT_QPA_PLATFORM") == "offscreen")
    shot = args.screenshot
    # a screenshot run must not touch the user's autosave journals
    jdir = tempfile.mkdtemp(prefix="kneetrack-shot-journal-") if shot else None
    win = MainWindow(enable_3d=not (args.no_3d or offscreen), interactive=shot is None,
                     auto_answer=False, journal_dir=jdir)
    try:
        if args.demo:
            win.open_demo()
        elif args.session:
            win.open_session(args.session)
        elif trial_path:
            win.open_path(trial_path) if args.init is None else win.open_trial(trial_path, init_dir=args.init)
    except InputError:
        win.shutdown()
        win.deleteLater()
        raise
    win.show()
    if shot:
        def grab():
            for v in win.views:
                v.render_now("raymarch")
            if win.scene_view is not None:
                win.scene_view.render_now()
            img = win.grab()
            Path(shot).parent.mkdir(parents=True, exist_ok=True)
            ok = img.save(str(shot))
            print(f"screenshot {'saved to' if ok else 'FAILED:'} {shot} ({img.width()}x{img.height()})")
            win._screenshot_ok = ok
            win.shutdown()
            win.close()
            app.quit()

        waited = {"ms": 0}

        def when_ready():
            # let background work that changes the picture (the knee model) finish first
            busy = win.knee_worker is not None and win.knee_worker.running
            if busy and waited["ms"] < 120000:
                waited["ms"] += 250
                QTimer.singleShot(250, when_ready)
                return
            QTimer.singleShot(300, grab)

        QTimer.singleShot(1200, when_ready)
        app.exec()
        return 0 if getattr(win, "_screenshot_ok", False) else 3
    rc = app.exec()
    return int(rc)
