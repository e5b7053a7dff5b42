"""Main window: docks, menus, dialogs and the wiring of state, views, logic and workers.

Everything that is not drawing or asking lives in :class:`app.logic.Workspace`
(Qt-free); this window only connects Qt signals, file dialogs and message
boxes to it, and owns the views and the background workers.
"""
from __future__ import annotations

import traceback
from pathlib import Path

from qtpy.QtCore import Qt, QTimer, Signal
from qtpy.QtWidgets import QApplication, QFileDialog, QLabel, QMainWindow, QMessageBox

from app.logic import Workspace, keybindings_markdown, load_keybindings
from app.logic.keys import default_steps
from app.widgets.assemble_dialog import AssembleTrialDialog
from app.widgets.key_filter import KeyFilter
from app.widgets.menus import RecentFiles, build_menus
from app.widgets.trial_docks import TrialDocks
from app.workers import GeneratorWorker, RegistrationRunner
from core.errors import InputError

__all__ = ["MainWindow"]


def _docked(name: str, empty=None):
    """A window attribute read from the open trial's :class:`TrialDocks` (``empty`` before)."""
    return property(lambda self: getattr(self.docks, name) if self.docks is not None else
                    (empty() if empty else None), doc=f"The open trial's ``{name}`` (see TrialDocks).")


class MainWindow(QMainWindow):
    """The review and correction window.

    Signals: ``export_finished(list files, str error)`` after a background export.

    Parameters
    ----------
    enable_3d : build the pyvistaqt 3D view (needs a real display/Xvfb).
    journal_dir : where autosave journals live (default ``~/.local/state/kneetrack/journals``).
    interactive : False for tests and screenshots: message boxes are not shown
        (their text goes to ``messages``) and questions get ``auto_answer``.
    build_knee_model : build the knee model in the background after opening a trial.
    """

    export_finished = Signal(list, str)

    def __init__(self, *, enable_3d: bool = True, journal_dir=None, interactive: bool = True,
                 auto_answer: bool = True, keybindings: dict | None = None, build_knee_model: bool = True):
        super().__init__()
        self.enable_3d, self.interactive, self.auto_answer = enable_3d, interactive, auto_answer
        self.build_knee_model = build_knee_model
        self.messages: list[str] = []
        self.kb = keybindings or load_keybindings()
        self.logic = Workspace(journal_dir=journal_dir, ask=self.ask, steps=default_steps(self.kb))
        self.logic.message.connect(self.info)
        self.logic.closing.connect(self._teardown)
        self.logic.opened.connect(self._build_views)
        self.docks: TrialDocks | None = None
        self.runner: RegistrationRunner | None = None
        self.knee_worker: GeneratorWorker | None = None
        self._export_worker: GeneratorWorker | None = None
        self._closed = False
        self.setWindowTitle("kneetrack")
        self.resize(1500, 950)
        placeholder = QLabel("Open a trial (File ▸ Open trial…) or the demo (File ▸ Open demo).")
        placeholder.setAlignment(Qt.AlignCenter)
        self.setCentralWidget(placeholder)
        self._build_menus()
        self.statusBar().showMessage("ready")
        self._keys = KeyFilter(self, self.kb, on_nudge=lambda *a, **k: self._guard(self.logic.nudge_key, *a, **k),
                               on_action=lambda name: self._guard(self.run_action, name),
                               active=lambda: self.state is not None)
        QApplication.instance().installEventFilter(self._keys)

    views, renderer, timeline = _docked("views", list), _docked("renderer"), _docked("timeline")
    pose_panel, display_panel, reg_panel = _docked("pose_panel"), _docked("display_panel"), _docked("reg_panel")
    scene_view, plots = _docked("scene_view"), _docked("plots")

    @property
    def state(self):
        """The open :class:`app.state.SessionState` (None before a trial is opened)."""
        return self.logic.state

    @property
    def resources(self):
        return self.logic.resources

    # ================================================================= messages
    def error(self, msg: str) -> None:
        """One-line error: a message box (interactive) or ``messages`` (tests)."""
        msg = str(msg).splitlines()[0] if str(msg) else "error"
        self.messages.append(msg)
        self.statusBar().showMessage(msg, 10000)
        if self.interactive:
            QMessageBox.warning(self, "kneetrack", msg)

    def info(self, msg: str) -> None:
        self.messages.append(msg)
        self.statusBar().showMessage(msg, 10000)

    def ask(self, title: str, text: str) -> bool:
        if not self.interactive:
            self.messages.append(f"? {text} -> {'yes' if self.auto_answer else 'no'}")
            return self.auto_answer
        return QMessageBox.question(self, title, text, QMessageBox.Yes | QMessageBox.No) == QMessageBox.Yes

    def _guard(self, fn, *a, **kw):
        """Run a user action; InputError -> one-line message box, never a traceback."""
        try:
            return fn(*a, **kw)
        except InputError as exc:
            self.error(str(exc))
        except Exception as exc:  # noqa: BLE001 - last resort, one line + stderr
            traceback.print_exc()
            self.error(f"internal error: {type(exc).__name__}: {exc}")
        return None

    # ================================================================= menus and keys
    def _slots(self) -> dict:
        lg = self.logic
        return {"open_trial": self._open_trial_dialog, "import_cfg": self._import_cfg_dialog,
                "assemble": self._assemble_dialog, "open_demo": self.open_demo, "open_session": self._open_session_dialog,
                "save_session": self.save_session, "save_session_as": lambda: self.save_session(ask_path=True),
                **{f"export_{k}": (lambda k=k: self._export_dialog(k))
                   for k in ("tra", "kinematics", "ligaments", "png", "mp4")},
                "quit": self.close, "undo": lg.undo, "redo": lg.redo,
                "next_suspect": lambda: lg.go_to_suspect(+1), "previous_suspect": lambda: lg.go_to_suspect(-1),
                "optimise_instant": self.optimise_instant, "track_forward": lambda: self.track("forward"),
                "track_backward": lambda: self.track("backward"), "cancel": self.cancel_run,
                "fit_images": lambda: [w.fit() for w in self.views], "show_keys": self.show_keys,
                "about": lambda: QMessageBox.about(self, "kneetrack", "kneetrack: 3D knee kinematics from "
                                                   "fluoroscopy by 2D/3D registration.")}

    def _build_menus(self):
        slots = self._slots()
        self.commands, recent = build_menus(self.menuBar(), self.kb, lambda name: self._guard(
            slots.get(name) or (lambda: self.run_action(name))))
        self.recent = RecentFiles(recent, lambda p: self._guard(self.open_path, p))
        self._update_enabled()

    def _update_enabled(self, *_):
        for name, reason in self.logic.reasons().items():
            if name in self.commands:
                self.commands[name].setEnabled(reason is None)
                self.commands[name].setToolTip(reason or "")

    def handle_key(self, ev) -> bool:
        """Dispatch a key press; True if it was a binding."""
        return self._keys.handle_key(ev)

    def run_action(self, name: str) -> None:
        """Run the command bound to key action ``name``."""
        if name == "open_trial" or self.state is None:
            return self._open_trial_dialog() if name == "open_trial" else None
        fn = self.logic.state_action(name) or {"play_pause": lambda: self.timeline.toggle_play(),
                                               **self._slots()}.get(name)
        if fn is not None:
            fn()

    def show_keys(self):
        txt = keybindings_markdown(self.kb)
        if not self.interactive:
            self.messages.append(txt)
            return
        box = QMessageBox(self)
        box.setWindowTitle("kneetrack keys")
        box.setTextFormat(Qt.MarkdownText)
        box.setText(txt)
        box.exec()

    # ================================================================= open (dialogs -> logic)
    def _delegate(name: str):  # noqa: N805 - a class-body helper
        return property(lambda self: getattr(self.logic, name), doc=f"``Workspace.{name}`` (app.logic).")

    open_trial, open_session = _delegate("open_trial"), _delegate("open_session")
    open_path, open_demo = _delegate("open_path"), _delegate("open_demo")

    def _pick(self, title: str, filt: str, start: str = "", *, save: bool = False) -> str:
        """A file chosen in a dialog ('' if cancelled; a save dialog asks before replacing)."""
        return (QFileDialog.getSaveFileName if save else QFileDialog.getOpenFileName)(self, title, start, filt)[0]

    def _open_trial_dialog(self):
        p = self._pick("Open trial or session", "Trial, Autoscoper cfg or session (trial.toml *.toml *.cfg *.json);;All files (*)")
        if p:
            self.open_path(p)

    def _open_session_dialog(self):
        p = self._pick("Open session", "kneetrack session (*.json)")
        if p:
            self.open_session(p)

    def _import_cfg_dialog(self):
        p = self._pick("Import Autoscoper .cfg", "Autoscoper config (*.cfg)")
        out = p and self._pick("Write trial.toml", "trial.toml (*.toml)", str(Path(p).with_name("trial.toml")),
                               save=True)
        if out:
            self.logic.import_cfg(p, out, overwrite=True)  # the save dialog asked about replacing

    def _assemble_dialog(self):
        dlg = AssembleTrialDialog(self)
        if dlg.exec() and dlg.written is not None:
            self.open_trial(dlg.written)

    # ================================================================= views
    def _build_views(self):
        st = self.state
        self.docks = TrialDocks(self, st, self.resources, enable_3d=self.enable_3d, on_message=self.info)
        rp = self.reg_panel
        rp.optimise_btn.clicked.connect(lambda: self._guard(self.optimise_instant))
        rp.fwd_btn.clicked.connect(lambda: self._guard(self.track, "forward"))
        rp.back_btn.clicked.connect(lambda: self._guard(self.track, "backward"))
        rp.cancel_btn.clicked.connect(self.cancel_run)
        self.runner = RegistrationRunner(st, self)
        self.runner.progress.connect(rp.set_progress)
        self.runner.finished.connect(self._run_finished)
        st.run_status_changed.connect(self._update_enabled)
        st.undo_changed.connect(self._update_enabled)
        st.dirty_changed.connect(self.setWindowModified)
        self._suspect_timer = QTimer(self, singleShot=True, interval=300)
        self._suspect_timer.timeout.connect(lambda: self._guard(self.logic.update_suspects))
        st.poses_changed.connect(lambda *a: self._suspect_timer.start())
        st.confidence_changed.connect(lambda *a: self._suspect_timer.start())
        self._update_enabled()
        self.recent.add(st.trial_path)
        self.setWindowTitle(self.logic.window_title() + "[*]")
        for v in self.views:
            v.schedule()
        self._start_knee_model()

    def _teardown(self):
        """Stop this trial's workers and close its views (idempotent)."""
        if self.knee_worker is not None:
            if self.knee_worker.running:  # a template transfer cannot be interrupted: let it finish
                self.statusBar().showMessage("finishing the knee model…")
            self.knee_worker.cancel()
            self.knee_worker.wait(120000)
            self.knee_worker = None
        if self._export_worker is not None:
            self._export_worker.wait(120000)
            self._export_worker = None
        if self.runner is not None:
            self.runner.shutdown()
            self.runner = None
        if self.docks is not None:
            self.docks.close()
            self.docks = None

    # ================================================================= knee model (background)
    def _start_knee_model(self):
        """Build the knee model (ligaments) in a worker; plots and 3D update when ready."""
        job = self.logic.knee_model_job() if self.build_knee_model else None
        if job is None:
            return
        self.knee_worker = self._background(job, self.set_knee_model, self._knee_model_failed)
        self.statusBar().showMessage("building the knee model (ligaments) in the background…", 5000)

    def _background(self, job, on_item, on_error, on_done=None, parent=None) -> GeneratorWorker:
        """Start generator ``job`` in a worker thread (app.workers); its items and errors come back here."""
        w = GeneratorWorker(job, parent)
        w.yielded.connect(on_item)
        w.failed.connect(on_error)
        if on_done is not None:
            w.finished.connect(on_done)
        w.start()
        return w

    def set_knee_model(self, model):
        """Use a knee model (from the background job, or given by a script)."""
        if self.logic.set_knee_model(model) and self.docks is not None:
            self.docks.knee_model_ready()

    def _knee_model_failed(self, msg: str):
        self.logic.knee_model_failed(msg)
        if self.plots is not None:
            self.plots.recompute()

    # ================================================================= registration
    def run_config(self):
        """The next run's :class:`core.runs.config.RunConfig`: the panel's Budget preset and optimiser."""
        return self.logic.run_config(self.reg_panel.speed.currentText(), self.reg_panel.optimizer.currentText())

    def _prepare_run(self, method: str) -> bool:
        """Check the run can start (InputError if not) and hand the runner its configuration."""
        self.logic.check_run(method)
        if self.runner.running:
            return False
        self.runner.config = self.run_config()
        return True

    def optimise_instant(self):
        if self._prepare_run("single"):
            self.runner.optimise_instant()

    def track(self, direction: str):
        """Track forward/backward from the current instant with the panel's method
        (MbMBT runs over the whole trial, whatever the direction)."""
        method = self.reg_panel.method.currentData()
        if self._prepare_run(method):
            self.runner.track_mbmbt() if method == "mbmbt" else self.runner.track(direction)

    def cancel_run(self):
        if self.runner is not None:
            self.runner.cancel()

    def _run_finished(self, cancelled: bool, error: str):
        self._guard(self.logic.update_suspects)
        self.error(error) if error else self.info(self.logic.run_finished_message(cancelled))

    # ================================================================= session and exports
    def save_session(self, path=None, *, ask_path: bool = False, overwrite: bool | None = None):
        """Save the session (a file dialog when interactive and no file is known, or ``ask_path``)."""
        if self.state is None:
            return None
        p = path or self.logic.session_path
        if self.interactive and (p is None or ask_path):
            start = str(p or Path(self.state.trial_path).with_name("session.kneetrack-session.json"))
            s = self._pick("Save session", "kneetrack session (*.json)", start, save=True)
            if not s:
                return None
            p, overwrite = s, True  # the file dialog already asked
        return self.logic.save_session(p, overwrite=overwrite)

    def _export_dialog(self, kind: str):
        here = Path(self.state.trial_path)
        if kind in ("png", "mp4"):
            p = self._pick(f"Export overlay {kind.upper()}", f"*.{kind}", str(here.with_name(f"overlay.{kind}")),
                           save=True)
            if p:
                self.logic.export_overlay(kind, self.renderer, p)
            return
        d = QFileDialog.getExistingDirectory(self, "Export folder", str(here.parent))
        if d:
            self.export(kind, d, background=kind != "tra")

    def export(self, kind: str, out_dir, *, force: bool | None = None, background: bool = False):
        """Export 'tra' | 'kinematics' | 'ligaments' into ``out_dir``; existing files are replaced
        only with ``force`` or after asking. ``background``: in a worker (the ligament export
        builds the knee model, seconds); the result arrives via ``export_finished(list, str)``."""
        force = self.logic.export_force(kind, out_dir, force)
        if not background:
            files = self.logic.export(kind, out_dir, force=force)
            self.info(self.logic.exported_message(files, out_dir))
            return files
        result = {}
        self.statusBar().showMessage(f"exporting {kind} to {out_dir}…")
        self._export_worker = self._background(
            lambda: self.logic.export_job(kind, out_dir, force=force), lambda files: result.setdefault("files", files),
            lambda msg: result.setdefault("error", msg), parent=self,
            on_done=lambda _c: self._export_done(result.get("files", []), result.get("error", ""), out_dir))
        return None

    def _export_done(self, files: list, err: str, out_dir) -> None:
        self.error(err) if err else self.info(self.logic.exported_message(files, out_dir))
        self._export_worker = None
        self.export_finished.emit(files, err)

    # ================================================================= close
    def closeEvent(self, ev):
        if self.state is not None and self.state.dirty and self.interactive:
            r = QMessageBox.question(self, "Unsaved changes", "Save the session before closing?",
                                     QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel)
            if r == QMessageBox.Cancel or (r == QMessageBox.Save and self.save_session() is None):
                ev.ignore()
                return
            if r == QMessageBox.Discard:
                self.logic.discard_changes()
        self.shutdown()
        super().closeEvent(ev)

    def shutdown(self):
        """Stop workers, close plotters, detach views, close the journal (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            QApplication.instance().removeEventFilter(self._keys)
        except RuntimeError:
            pass
        self.logic.close()
        self._teardown()
