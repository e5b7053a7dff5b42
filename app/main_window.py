"""Main window: docks, menus, dialogs and the wiring of state, views, logic and workers.

Everything that is not drawing or asking lives in :class:`app.logic.Workspace`
(Qt-free); this window only connects Qt signals, file dialogs and message
boxes to it, and owns the views and the background workers.
"""
from __future__ import annotations

import gc
import sys
import traceback
from pathlib import Path

from qtpy.QtCore import Qt, QTimer, Signal
from qtpy.QtWidgets import QApplication, QDialog, QFileDialog, QLabel, QMainWindow, QMessageBox

from app.logic import Workspace, keybindings_markdown, load_keybindings
from app.logic.keys import default_steps
from app.widgets.assemble_dialog import AssembleTrialDialog
from app.widgets.key_filter import KeyFilter
from app.widgets.menus import RecentFiles, build_menus
from app.widgets.trial_docks import TrialDocks
from app.workers import BackgroundFsync, GeneratorWorker, RegistrationRunner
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
        # a worker thread (a registration, a render) holds the GIL in slices of this length: 1 ms instead of
        # Python's 5 ms keeps the event loop's waits for it short (process-wide; the numba kernels release it)
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        self.enable_3d, self.interactive, self.auto_answer = enable_3d, interactive, auto_answer
        self.build_knee_model = build_knee_model
        self.messages: list[str] = []
        self.kb = keybindings or load_keybindings()
        self.logic = Workspace(journal_dir=journal_dir, ask=self.ask, steps=default_steps(self.kb))
        self._fsync = BackgroundFsync()
        self.logic.journal_sync = self._fsync
        self.logic.message.connect(self.info)
        self.logic.closing.connect(self._teardown)
        self.logic.opened.connect(self._build_views)
        self.docks: TrialDocks | None = None
        self.runner: RegistrationRunner | None = None
        self.knee_worker: GeneratorWorker | None = None
        self._export_worker: GeneratorWorker | None = None
        self._closed = False
        self.setWindowTitle("kneetrack")
        self.resize(1360, 740)   # fits a 1366 x 768 screen; larger screens: maximise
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
                "assemble": self._assemble_dialog, "ssm_reconstruct": self._ssm_dialog, "open_demo": self.open_demo, "open_session": self._open_session_dialog,
                "save_session": self.save_session, "save_session_as": lambda: self.save_session(ask_path=True),
                **{f"export_{k}": (lambda k=k: self._export_dialog(k))
                   for k in ("tra", "kinematics", "ligaments", "png", "mp4")},
                "quit": self.close, "undo": lg.undo, "redo": lg.redo,
                "next_suspect": lambda: lg.go_to_suspect(+1), "previous_suspect": lambda: lg.go_to_suspect(-1),
                "optimise_instant": self.optimise_instant, "track_forward": lambda: self.track("forward"),
                "track_backward": lambda: self.track("backward"), "cancel": self.cancel_run,
                "fit_images": lambda: [w.fit() for w in self.views], "show_keys": self.show_keys,
                "copy_pose": lg.copy_pose, "paste_pose": lg.paste_pose, "interpolate": lg.interpolate,
                "place_bone": self.start_place, "track_dialog": self.track_dialog,
                "load_results": self._load_results_dialog,
                "frame_3d": lambda: self.scene_view.frame_bones() if self.scene_view is not None else None,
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
            a = self.commands.get(name)
            if a is not None and (a.isEnabled() != (reason is None) or a.toolTip() != (reason or "")):
                a.setEnabled(reason is None)      # only what changed: setToolTip costs ~0.1 ms per action
                a.setToolTip(reason or "")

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
    open_demo = _delegate("open_demo")

    def open_path(self, path) -> bool:
        """Open a trial, a session or an Autoscoper ``.cfg`` (asking what the cfg lacks first)."""
        if str(path).lower().endswith(".cfg"):
            answers = self.ask_cfg_options(path)
            return False if answers is None else self.logic.open_cfg(path, answers)
        return self.logic.open_path(path)

    def ask_cfg_options(self, cfg_path) -> dict | None:
        """The cfg-options dialog's answers for ``cfg_path`` (None: cancelled). Non-interactive windows
        call ``cfg_dialog_hook(dialog) -> bool`` (accept?) instead of showing it (tests answer there)."""
        from app.widgets.cfg_dialog import CfgOptionsDialog
        dlg = CfgOptionsDialog(self.logic.cfg_questions(cfg_path), self)
        if self.interactive:
            ok = dlg.exec() == QDialog.Accepted
        else:
            hook = getattr(self, "cfg_dialog_hook", None)
            ok = bool(hook(dlg)) if hook is not None else self.auto_answer
        answers = dlg.answers() if ok else None
        dlg.deleteLater()
        return answers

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
        answers = self.ask_cfg_options(p) if p else None
        out = answers is not None and self._pick("Write trial.toml", "trial.toml (*.toml)",
                                                 str(Path(p).with_name("trial.toml")), save=True)
        if out:
            self.logic.import_cfg(p, out, overwrite=True, answers=answers)  # the save dialog asked about replacing

    def _load_results_dialog(self):
        d = QFileDialog.getExistingDirectory(self, "Tracking results folder (<bone>.tra + timeline.csv)",
                                             str(Path(self.state.trial_path).parent))
        if d:
            self.logic.load_results(d)

    # ================================================================= click-to-place
    def start_place(self, *, optimise: bool = True):
        """Place the active bone: click its centre in each view imaging this instant (one view: its depth
        is kept); then, with ``optimise``, the instant is optimised from there. Esc stops placing."""
        st = self.state
        if st is None:
            return
        cams = st.cameras_at(st.current_index)
        self._place = {"bone": st.active_bone, "clicks": {}, "cams": cams, "optimise": optimise}
        for v in self.views:
            v.on_place = self._place_click if v.camera_name in cams else None
            v.schedule()
        self.info(f"placing {st.active_bone}: click its centre in {' and '.join(cams)}")

    def _place_click(self, cam_name: str, u_px: float, v_px: float):
        pl = getattr(self, "_place", None)
        if pl is None:
            return
        view = next(v for v in self.views if v.camera_name == cam_name)
        pl["clicks"][cam_name] = (view._image_camera(), (u_px, v_px))
        view.on_place = None
        view.schedule()
        if set(pl["clicks"]) >= set(pl["cams"]):
            self.stop_place()
            self._guard(self.logic.place_bone, pl["bone"], list(pl["clicks"].values()))
            if pl["optimise"] and self.runner is not None and not self.runner.running:
                self._guard(self.optimise_instant)

    def stop_place(self):
        self._place = None
        for v in self.views:
            if v.on_place is not None:
                v.on_place = None
                v.schedule()

    def _ssm_dialog(self):
        from app.widgets.ssm_dialog import SsmDialog   # SSM reconstruction (issue 17)
        SsmDialog(self, target_trial=str(getattr(self.state, "trial_path", "") or "")).exec()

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
        rp.dialog_btn.clicked.connect(lambda: self._guard(self.track_dialog))
        self.runner = RegistrationRunner(st, self)
        self.runner.progress.connect(rp.set_progress)
        self.runner.stage.connect(lambda msg: self.statusBar().showMessage(msg, 5000))   # AIMT's stages
        self.runner.finished.connect(self._run_finished)
        st.run_status_changed.connect(self._update_enabled)
        st.undo_changed.connect(self._update_enabled)
        st.dirty_changed.connect(self.setWindowModified)
        self._suspect_timer = QTimer(self, singleShot=True, interval=800)
        self._suspect_timer.timeout.connect(lambda: self._guard(self.logic.update_suspects))
        st.poses_changed.connect(lambda *a: self._suspect_timer.start())
        st.confidence_changed.connect(lambda *a: self._suspect_timer.start())
        self._update_enabled()
        self.recent.add(st.trial_path)
        self.setWindowTitle(self.logic.window_title() + "[*]")
        for v in self.views:
            v.schedule()
        self._start_knee_model()
        # what is loaded now (volumes, meshes, caches: millions of objects) is kept for the whole session:
        # exempt it from the cyclic garbage collector, whose full passes over it stalled the event loop
        # (1-2 s pauses while a run streamed results)
        gc.collect()
        gc.freeze()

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
        if method == "aimt" and self.reg_panel.aimt_reason:
            raise InputError(f"cannot register with AIMT: {self.reg_panel.aimt_reason}")
        if self.runner.running:
            return False
        self.runner.config = self.run_config()
        if method == "aimt":       # the views interpolate as the run does
            for v in self.views:
                v.aimt_config = self.runner.config.aimt
        return True

    def optimise_instant(self):
        """Optimise this instant (method 'aimt' in the panel: on the real + interpolated pair)."""
        method = "aimt" if self.reg_panel.method.currentData() == "aimt" else "single"
        if self._prepare_run(method):
            self.runner.optimise_instant(method="aimt") if method == "aimt" else self.runner.optimise_instant()

    def track(self, direction: str):
        """Track forward/backward from the current instant with the panel's method
        (MbMBT runs over the whole trial, whatever the direction)."""
        method = self.reg_panel.method.currentData()
        if self._prepare_run(method):
            self.runner.track_mbmbt() if method == "mbmbt" else self.runner.track(direction, method=method)

    def cancel_run(self):
        if getattr(self, "_place", None) is not None:
            self.stop_place()
            return
        if self.runner is not None:
            self.runner.cancel()

    def track_dialog(self, options: dict | None = None):
        """Register > Track…: range, direction, passes, suspects only (``options``: skip the dialog)."""
        if options is None:
            from app.widgets.track_dialog import TrackDialog
            dlg = TrackDialog(self.state, self, method=self.reg_panel.method.currentData(),
                              aimt_reason=self.reg_panel.aimt_reason)
            hook = getattr(self, "track_dialog_hook", None)
            ok = (dlg.exec() == QDialog.Accepted) if self.interactive else bool(hook(dlg) if hook else False)
            options = dlg.options() if ok else None
            dlg.deleteLater()
            if options is None:
                return
        method = options.get("method", "single")
        if not self._prepare_run(method):
            return
        self.state.update_view(follow_tracker=bool(options.get("follow", self.state.view.follow_tracker)))
        self.runner.track_range(options["start"], options["stop"], options.get("direction", "forward"),
                                passes=int(options.get("passes", 1)),
                                suspects_only=bool(options.get("suspects_only", False)), method=method)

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
                self.export_overlay(kind, p)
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

    def export_overlay(self, kind: str, path):
        """PNG of this instant, or MP4 of all instants in a worker thread (its own renderer, so the views'
        caches are not shared); the result arrives via ``export_finished``."""
        if kind == "png":
            return self.logic.export_overlay(kind, self.renderer, path)
        from app.exports import export_overlay_mp4
        from app.overlay import OverlayRenderer
        renderer = OverlayRenderer(self.state, self.resources)
        result = {}
        self.statusBar().showMessage(f"writing {path} in the background…")
        self._export_worker = self._background(
            lambda: iter([export_overlay_mp4(renderer, path, overwrite=True)]),   # the file dialog asked
            lambda f: result.setdefault("files", [f]), lambda msg: result.setdefault("error", msg), parent=self,
            on_done=lambda _c: self._export_done(result.get("files", []), result.get("error", ""),
                                                 Path(path).parent))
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
        self._fsync.stop()
