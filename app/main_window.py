"""Main window: docks, menus, key bindings, wiring of state, views, workers.

Key handling: one application event filter maps key presses inside this
window to the actions of ``resources/keybindings.toml`` (so the same path
serves real keyboards and ``qtbot.keyClick``); text fields keep their keys.
Menu items show their key in the menu text but do not register a second
(QAction) shortcut.
"""
from __future__ import annotations

import tomllib
import traceback
from importlib import resources as ir
from pathlib import Path

from qtpy.QtCore import QEvent, QObject, QSettings, Qt, QTimer, Signal
from qtpy.QtGui import QAction, QKeySequence
from qtpy.QtWidgets import (QAbstractSpinBox, QApplication, QDockWidget, QFileDialog, QGridLayout, QLabel,
                            QLineEdit, QMainWindow, QMessageBox, QTextEdit, QWidget)

from app import loading
from app.loading import Resources, feature_reason
from app.overlay import OverlayRenderer
from app.session import Journal, apply_session, journal_path_for, read_journal, read_session, save_session
from app.state import RunStatus, SessionState
from app.views.radiograph_view import RadiographView
from app.views.timeline_view import TimelineWidget
from app.widgets.panels import DisplayPanel, PosePanel, RegistrationPanel
from core.errors import InputError, OutputExistsError

__all__ = ["MainWindow", "load_keybindings", "keybindings_markdown"]

NUDGE_DOFS = {"tx": 0, "ty": 1, "tz": 2, "rx": 3, "ry": 4, "rz": 5}
#: joint-mode mapping of the six nudge keys -> (JointCoordinates index, sign)
#: JC order: flexion_deg, adduction_deg, internal_rotation_deg, anterior_mm, proximal_mm, medial_mm
JOINT_DOFS = {"tx": (5, +1), "ty": (4, -1), "tz": (3, +1), "rx": (0, +1), "ry": (1, +1), "rz": (2, +1)}


def load_keybindings(path=None) -> dict:
    """The key binding table (``resources/keybindings.toml`` unless ``path``)."""
    if path is None:
        text = ir.files("resources").joinpath("keybindings.toml").read_text(encoding="utf-8")
    else:
        text = Path(path).read_text(encoding="utf-8")
    return tomllib.loads(text)


def _norm_key(s: str) -> str:
    return QKeySequence(s).toString(QKeySequence.PortableText)


def keybindings_markdown(kb: dict | None = None) -> str:
    """Markdown table of the bindings (Help > Keys and the README)."""
    kb = kb or load_keybindings()
    cam = {"tx": "translate along camera x (image right)", "ty": "translate along camera y (image down)",
           "tz": "translate along camera z (away from the source)", "rx": "rotate about camera x",
           "ry": "rotate about camera y", "rz": "rotate about camera z (in-plane)"}
    jc_names = ["flexion", "adduction", "internal rotation", "anterior", "proximal", "medial"]
    rows = ["| Keys (− / +) | Camera frame (active bone) | Joint mode G (tibia, Grood–Suntay) |", "|---|---|---|"]
    nd = kb.get("nudge", {})
    for d, text in cam.items():
        k, sgn = JOINT_DOFS[d]
        minus, plus = nd.get(d + "_minus", "?"), nd.get(d + "_plus", "?")
        up, down = (plus, minus) if sgn > 0 else (minus, plus)
        rows.append(f"| {minus} / {plus} | {text} | {jc_names[k]} + with {up}, − with {down} |")
    rows.append("| Shift + nudge key | coarse step (× coarse_factor) | same |")
    rows += ["", "| Key | Action |", "|---|---|"]
    for a, k in kb.get("actions", {}).items():
        rows.append(f"| {k} | {a.replace('_', ' ')} |")
    for a, k in kb.get("mouse", {}).items():
        rows.append(f"| mouse | {k} |")
    s = kb.get("steps", {})
    rows.append(f"\nDefault steps: {s.get('translation_mm')} mm, {s.get('rotation_deg')} deg, "
                f"coarse factor {s.get('coarse_factor')}.")
    return "\n".join(rows)


class _KeyFilter(QObject):
    def __init__(self, window: "MainWindow"):
        super().__init__(window)
        self.window = window

    def eventFilter(self, obj, ev):
        if ev.type() != QEvent.KeyPress or not isinstance(obj, QWidget):
            return False
        try:
            if obj.window() is not self.window:
                return False
        except RuntimeError:
            return False
        focus = QApplication.focusWidget()
        if isinstance(focus, (QLineEdit, QAbstractSpinBox, QTextEdit)) and not (ev.modifiers() & Qt.ControlModifier):
            return False
        return self.window.handle_key(ev)


class MainWindow(QMainWindow):
    """The review and correction window.

    Signals: ``export_finished(list files, str error)`` after a background export.

    Parameters
    ----------
    enable_3d : build the pyvistaqt 3D view (needs a real display/Xvfb).
    journal_dir : where autosave journals live (default ``~/.local/state/kneetrack/journals``).
    interactive : False for tests and screenshots: message boxes are not shown
        (their text goes to ``messages``) and questions get ``auto_answer``.
    """

    export_finished = Signal(list, str)

    def __init__(self, *, enable_3d: bool = True, journal_dir=None, interactive: bool = True,
                 auto_answer: bool = True, keybindings: dict | None = None, build_knee_model: bool = True):
        super().__init__()
        self.build_knee_model = build_knee_model
        self.knee_worker = None
        self._export_worker = None
        self.setWindowTitle("kneetrack")
        self.resize(1500, 950)
        self.enable_3d = enable_3d
        self.journal_dir = journal_dir
        self.interactive = interactive
        self.auto_answer = auto_answer
        self.messages: list[str] = []
        self.kb = keybindings or load_keybindings()
        self.keymap = self._build_keymap(self.kb)
        self.state: SessionState | None = None
        self.resources: Resources | None = None
        self.renderer: OverlayRenderer | None = None
        self.views: list[RadiographView] = []
        self.journal: Journal | None = None
        self.session_path: Path | None = None
        self.runner = None
        self.config_override = None  # a core.registration.tracking.TrackingConfig used instead of the panel's (scripts, tests)
        self.scene_view = None
        self.plots = None
        self._docks: list[QDockWidget] = []
        self._panels: list = []
        self._closed = False
        self._placeholder = QLabel("Open a trial (File ▸ Open trial…) or the demo (File ▸ Open demo).")
        self._placeholder.setAlignment(Qt.AlignCenter)
        self.setCentralWidget(self._placeholder)
        self._build_menus()
        self.statusBar().showMessage("ready")
        self._filter = _KeyFilter(self)
        QApplication.instance().installEventFilter(self._filter)

    # ================================================================= dialogs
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

    # ================================================================= menus
    def _act(self, menu, text, slot, key_action: str | None = None, *, reason: str | None = None, checkable=False):
        key = self.kb.get("actions", {}).get(key_action, "") if key_action else ""
        a = QAction(text + (f"\t{key}" if key else ""), self)
        a.setCheckable(checkable)
        a.triggered.connect(lambda *_: self._guard(slot))
        if reason:
            a.setEnabled(False)
            a.setToolTip(f"Not available yet: {reason}")
            a.setStatusTip(f"Not available yet: {reason}")
            a.setText(a.text().split("\t")[0] + " (not available yet)" + (f"\t{key}" if key else ""))
        menu.addAction(a)
        return a

    def _build_menus(self):
        mb = self.menuBar()
        mb.setToolTipsVisible = getattr(mb, "setToolTipsVisible", lambda *_: None)
        f = mb.addMenu("&File")
        f.setToolTipsVisible(True)
        self.a_open = self._act(f, "Open trial…", self._open_trial_dialog, "open_trial")
        self.a_import = self._act(f, "Import Autoscoper .cfg…", self._import_cfg_dialog,
                                  reason=feature_reason("autoscoper_cfg") or feature_reason("trial_writer"))
        self.a_assemble = self._act(f, "Assemble trial from files…", self._assemble_dialog,
                                    reason=feature_reason("trial_writer"))
        self.a_demo = self._act(f, "Open demo", self.open_demo, reason=feature_reason("demo"))
        self.recent_menu = f.addMenu("Recent")
        self._fill_recent()
        f.addSeparator()
        self.a_open_session = self._act(f, "Open session…", self._open_session_dialog)
        self.a_save = self._act(f, "Save session", lambda: self.save_session(), "save_session")
        self.a_save_as = self._act(f, "Save session as…", lambda: self.save_session(ask_path=True))
        f.addSeparator()
        ex = f.addMenu("Export")
        ex.setToolTipsVisible(True)
        self.a_export_tra = self._act(ex, ".tra per bone…", lambda: self._export_dialog("tra"))
        kin_reason = feature_reason("exports") or feature_reason("anatomy")
        self.a_export_kin = self._act(ex, "kinematics.csv + .mot…", lambda: self._export_dialog("kinematics"),
                                      reason=kin_reason)
        self.a_export_lig = self._act(ex, "ligaments.csv…", lambda: self._export_dialog("ligaments"),
                                      reason=feature_reason("exports") or feature_reason("kneemodel"))
        self.a_export_png = self._act(ex, "Overlay PNG (current instant)…", lambda: self._export_dialog("png"))
        self.a_export_mp4 = self._act(ex, "Overlay MP4 (all instants)…", lambda: self._export_dialog("mp4"))
        f.addSeparator()
        self._act(f, "Quit", self.close)

        e = mb.addMenu("&Edit")
        self.a_undo = self._act(e, "Undo", self.undo, "undo")
        self.a_redo = self._act(e, "Redo", self.redo, "redo")
        e.addSeparator()
        self._act(e, "Toggle keyframe", lambda: self.state and self.state.toggle_keyframe(), "keyframe")
        self._act(e, "Toggle flag (suspect)", lambda: self.state and self.state.toggle_flag(), "flag")
        self._act(e, "Next automatic suspect", lambda: self.go_to_suspect(+1), "next_suspect")
        self._act(e, "Previous automatic suspect", lambda: self.go_to_suspect(-1), "previous_suspect")
        self._act(e, "Next bone", lambda: self.state and self.state.cycle_active_bone(), "next_bone")
        self._act(e, "Next nudge camera", lambda: self.state and self.state.cycle_nudge_camera(), "next_camera")

        r = mb.addMenu("&Register")
        r.setToolTipsVisible(True)
        tr = feature_reason("tracking")
        self.a_optimise = self._act(r, "Optimise this instant", self.optimise_instant, "optimise_instant", reason=tr)
        self.a_fwd = self._act(r, "Track forward from here", lambda: self.track("forward"), "track_forward", reason=tr)
        self.a_back = self._act(r, "Track backward from here", lambda: self.track("backward"), "track_backward",
                                reason=tr)
        self.a_cancel = self._act(r, "Cancel", self.cancel_run, "cancel")

        v = mb.addMenu("&View")
        self.view_menu = v
        self._act(v, "Cycle overlay mode", self.cycle_overlay, "overlay_mode")
        self._act(v, "Fit images", lambda: [w.fit() for w in self.views])

        h = mb.addMenu("&Help")
        self._act(h, "Keys…", self.show_keys)
        self._act(h, "About", lambda: QMessageBox.about(self, "kneetrack",
                                                         "kneetrack: 3D knee kinematics from fluoroscopy "
                                                         "by 2D/3D registration."))
        self._update_enabled()

    def _fill_recent(self):
        self.recent_menu.clear()
        rec = self._settings().value("recent", []) or []
        if isinstance(rec, str):
            rec = [rec]
        for p in rec[:10]:
            a = QAction(p, self)
            a.triggered.connect(lambda *_, p=p: self._guard(self.open_path, p))
            self.recent_menu.addAction(a)
        self.recent_menu.setEnabled(bool(rec))

    def _settings(self) -> QSettings:
        return QSettings("kneetrack", "kneetrack")

    def _add_recent(self, p: str):
        s = self._settings()
        rec = s.value("recent", []) or []
        if isinstance(rec, str):
            rec = [rec]
        rec = [p] + [x for x in rec if x != p]
        s.setValue("recent", rec[:10])
        self._fill_recent()

    def _update_enabled(self):
        has = self.state is not None
        for a in (self.a_save, self.a_save_as, self.a_export_tra, self.a_export_png, self.a_export_mp4,
                  self.a_undo, self.a_redo):
            a.setEnabled(has)
        if has:
            self.a_undo.setEnabled(self.state.can_undo)
            self.a_redo.setEnabled(self.state.can_redo)
            running = self.state.run_status != RunStatus.IDLE
            self.a_cancel.setEnabled(self.state.run_status == RunStatus.RUNNING)
            for a in (self.a_optimise, self.a_fwd, self.a_back):
                a.setEnabled(not running and feature_reason("tracking") is None)
        else:
            self.a_cancel.setEnabled(False)

    # ================================================================= keys
    def _build_keymap(self, kb: dict) -> dict:
        km = {}
        for name, key in kb.get("nudge", {}).items():
            dof, sign = name.split("_")
            km[_norm_key(key)] = ("nudge", dof, +1 if sign == "plus" else -1, False)
            km[_norm_key("Shift+" + key)] = ("nudge", dof, +1 if sign == "plus" else -1, True)
        for name, key in kb.get("actions", {}).items():
            km[_norm_key(key)] = ("action", name)
        return km

    def handle_key(self, ev) -> bool:
        """Dispatch a key press; True if it was a binding."""
        if self.state is None:
            if ev.matches(QKeySequence.Open) or _norm_key("Ctrl+O") == self._event_key(ev):
                self._guard(self._open_trial_dialog)
                return True
            return False
        k = self._event_key(ev)
        b = self.keymap.get(k)
        if b is None:
            return False
        if b[0] == "nudge":
            self._guard(self.nudge_key, b[1], b[2], coarse=b[3])
            return True
        self._guard(self.run_action, b[1])
        return True

    @staticmethod
    def _event_key(ev) -> str:
        mods = ev.modifiers() & (Qt.ShiftModifier | Qt.ControlModifier | Qt.AltModifier | Qt.MetaModifier)
        key = ev.key()
        if key in (Qt.Key_Shift, Qt.Key_Control, Qt.Key_Alt, Qt.Key_Meta):
            return ""
        if key == Qt.Key_Backtab:
            key = Qt.Key_Tab
        try:
            seq = QKeySequence(mods.value | key if hasattr(mods, "value") else int(mods) | key)
        except TypeError:
            seq = QKeySequence(ev.keyCombination())
        return seq.toString(QKeySequence.PortableText)

    def run_action(self, name: str) -> None:
        st = self.state
        acts = {
            "next_instant": lambda: st.step_current(+1),
            "previous_instant": lambda: st.step_current(-1),
            "first_instant": lambda: st.set_current(0),
            "last_instant": lambda: st.set_current(st.n_instants - 1),
            "play_pause": lambda: self.timeline.toggle_play(),
            "next_bone": st.cycle_active_bone,
            "next_camera": st.cycle_nudge_camera,
            "joint_mode": self.toggle_joint_mode,
            "keyframe": st.toggle_keyframe,
            "flag": st.toggle_flag,
            "next_suspect": lambda: self.go_to_suspect(+1),
            "previous_suspect": lambda: self.go_to_suspect(-1),
            "undo": self.undo,
            "redo": self.redo,
            "optimise_instant": self.optimise_instant,
            "track_forward": lambda: self.track("forward"),
            "track_backward": lambda: self.track("backward"),
            "cancel": self.cancel_run,
            "overlay_mode": self.cycle_overlay,
            "save_session": lambda: self.save_session(),
            "open_trial": self._open_trial_dialog,
        }
        fn = acts.get(name)
        if fn is not None:
            fn()

    def _busy(self) -> bool:
        if self.state is not None and self.state.run_status != RunStatus.IDLE:
            self.info("registration running: edits are disabled until it finishes or is cancelled")
            return True
        return False

    def nudge_key(self, dof: str, sign: int, *, coarse: bool = False) -> None:
        st = self.state
        if self._busy():
            return
        if st.joint_mode and st.active_bone == "tibia":
            self.joint_nudge(dof, sign, coarse=coarse)
            return
        st.nudge(NUDGE_DOFS[dof], sign, coarse=coarse)

    def joint_reason(self) -> str | None:
        r = feature_reason("kinematics") or feature_reason("anatomy")
        if r:
            return r
        if self.resources is not None and not {"femur", "tibia"} <= set(self.resources.acs):
            return "femur/tibia anatomical frames could not be computed for this trial"
        return None

    def toggle_joint_mode(self) -> None:
        r = self.joint_reason()
        if r:
            self.info(f"joint-coordinate nudges not available: {r}")
            return
        self.state.set_joint_mode(not self.state.joint_mode)
        if self.state.joint_mode:
            self.state.set_active_bone("tibia")

    def joint_nudge(self, dof: str, sign: int, *, coarse: bool = False) -> None:
        """Nudge the tibia by one step of a Grood–Suntay coordinate (femur fixed)."""
        from core.knee.kinematics import JointCoordinates, grood_suntay, relative_pose_from_joint
        st = self.state
        acs_f, acs_t = self.resources.acs["femur"], self.resources.acs["tibia"]
        Tf = st.display_pose("femur")
        Tt = st.display_pose("tibia")
        jc = grood_suntay(Tf, Tt, acs_f, acs_t, st.side).as_array()
        k, s = JOINT_DOFS[dof]
        step = st.steps.rotation_deg if k < 3 else st.steps.translation_mm
        if coarse:
            step *= st.steps.coarse_factor
        jc = jc.copy()
        jc[k] += sign * s * step
        T_femur_from_tibia = relative_pose_from_joint(JointCoordinates.from_array(jc), acs_f, acs_t, st.side)
        st.set_pose_from_joint_delta(Tf @ T_femur_from_tibia)

    def undo(self):
        if self.state is not None and not self._busy():
            self.state.undo()

    def redo(self):
        if self.state is not None and not self._busy():
            self.state.redo()

    def cycle_overlay(self):
        modes = ["blend", "edges", "off"]
        v = self.state.view
        self.state.update_view(overlay_mode=modes[(modes.index(v.overlay_mode) + 1) % 3])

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

    # ================================================================= open / close
    def _open_trial_dialog(self):
        p, _ = QFileDialog.getOpenFileName(self, "Open trial or session", "",
                                           "Trial or session (trial.toml *.toml *.json);;All files (*)")
        if p:
            self.open_path(p)

    def open_path(self, p):
        p = str(p)
        if p.endswith(".json"):
            self.open_session(p)
        else:
            self.open_trial(p)

    def _import_cfg_dialog(self):
        p, _ = QFileDialog.getOpenFileName(self, "Import Autoscoper .cfg", "", "Autoscoper config (*.cfg)")
        if not p:
            return
        out, _ = QFileDialog.getSaveFileName(self, "Write trial.toml", str(Path(p).with_name("trial.toml")),
                                             "trial.toml (*.toml)")
        if out:
            self.import_cfg(p, out, overwrite=True)  # the save dialog asked about replacing

    def import_cfg(self, cfg_path, out_toml, *, overwrite: bool = False):
        """Autoscoper .cfg -> trial.toml (atomic, no silent overwrite) -> open it."""
        import warnings

        from core.io.autoscoper_cfg import cfg_to_trial_dict, read_autoscoper_cfg
        from core.io.trial import write_trial_toml
        with warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")
            d = cfg_to_trial_dict(read_autoscoper_cfg(cfg_path), Path(out_toml).parent)
        try:
            p = write_trial_toml(out_toml, d["name"], d["side"], d["cameras"], d["bones"], overwrite=overwrite)
        except InputError:
            raise
        except ValueError as exc:
            raise InputError(f"{cfg_path}: {exc}") from None
        for w_ in warned:
            self.info(str(w_.message).splitlines()[0])
        self.open_trial(p)
        return p

    def _assemble_dialog(self):
        from app.widgets.assemble_dialog import AssembleTrialDialog
        dlg = AssembleTrialDialog(self)
        if dlg.exec() and dlg.written is not None:
            self.open_trial(dlg.written)

    def open_demo(self):
        from app.commands.gui import demo_trial_path
        self.open_trial(demo_trial_path(), init_dir=Path(demo_trial_path()).parent.parent / "init")

    def _open_session_dialog(self):
        p, _ = QFileDialog.getOpenFileName(self, "Open session", "", "kneetrack session (*.json)")
        if p:
            self.open_session(p)

    def open_session(self, path) -> None:
        doc = read_session(path)
        self.open_trial(doc["trial"], session_doc=doc, session_path=Path(path))

    def open_trial(self, path, *, init_dir=None, session_doc=None, session_path=None, recover: bool | None = None):
        """Open a trial (optionally a session on it); offers journal recovery."""
        if not self._confirm_discard():
            return False
        state, res = loading.open_trial(path, init_dir=init_dir if init_dir and Path(init_dir).is_dir() else None)
        self._teardown()
        self.state, self.resources = state, res
        steps = self.kb.get("steps", {})
        for k in ("translation_mm", "rotation_deg", "coarse_factor"):
            if k in steps:
                setattr(state.steps, k, float(steps[k]))
        if session_doc is not None:
            apply_session(state, session_doc)
        self.session_path = Path(session_path) if session_path else None
        jpath = journal_path_for(state.trial_path, self.journal_dir)
        header, recs = read_journal(jpath)
        recovered = False
        if recs:
            want = recover if recover is not None else self.ask(
                "Recover unsaved edits?",
                f"An autosave journal with {len(recs)} unsaved change(s) exists for this trial "
                f"(from {header.get('time_utc', '?')}). Recover them?")
            if want:
                base = header.get("session")
                if base and Path(base).is_file() and session_doc is None:
                    apply_session(state, read_session(base))
                    self.session_path = Path(base)
        self.journal = Journal(jpath, state, session_path=self.session_path)
        if recs and want:
            for r in recs:
                state.apply_record(r)
            recovered = True
        elif recs:
            self.journal.restart(self.session_path)
        self._build_views()
        self._suspect_timer = QTimer(self)
        self._suspect_timer.setSingleShot(True)
        self._suspect_timer.setInterval(300)
        self._suspect_timer.timeout.connect(self._update_suspects)
        state.poses_changed.connect(lambda *a: self._suspect_timer.start())
        self._update_suspects()
        self._add_recent(state.trial_path)
        self.setWindowTitle(f"kneetrack — {Path(state.trial_path).parent.name}"
                            + (f" — {self.session_path.name}" if self.session_path else "") + "[*]")
        msg = f"opened {state.trial_path}: {len(state.camera_names)} camera(s), {len(state.bone_names)} bone(s), " \
              f"{state.n_instants} instants"
        if recovered:
            msg += f"; recovered {len(recs)} change(s) from the journal"
        if state.suspects:
            msg += f"; {len(state.suspect_indices())} suspect instant(s) to review (N)"
        if res.messages:
            msg += "; " + "; ".join(res.messages)
        self.info(msg)
        return True

    def _confirm_discard(self) -> bool:
        if self.state is None or not self.state.dirty:
            return True
        return self.ask("Unsaved changes", "Discard the unsaved changes of the current session?")

    def _teardown(self):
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
        for p in self._panels:
            if hasattr(p, "detach"):
                p.detach()
        self._panels.clear()
        for v in self.views:
            v.detach()
        self.views.clear()
        if self.scene_view is not None:
            self.scene_view.close_plotter()
            self.scene_view = None
        for d in self._docks:
            self.removeDockWidget(d)
            d.deleteLater()
        self._docks.clear()
        if self.journal is not None:
            self.journal.discard() if (self.state is not None and not self.state.dirty) else self.journal.detach()
            self.journal = None

    def _dock(self, title: str, w: QWidget, area, name: str) -> QDockWidget:
        d = QDockWidget(title, self)
        d.setObjectName(name)
        d.setWidget(w)
        self.addDockWidget(area, d)
        self._docks.append(d)
        return d

    def _build_views(self):
        st, res = self.state, self.resources
        self.renderer = OverlayRenderer(st, res)
        central = QWidget()
        grid = QGridLayout(central)
        grid.setContentsMargins(2, 2, 2, 2)
        for k, cam in enumerate(st.camera_names):
            v = RadiographView(st, self.renderer, cam)
            v.activated.connect(st.set_nudge_camera)
            grid.addWidget(v, 0, k)
            self.views.append(v)
        self.setCentralWidget(central)
        self._placeholder = None
        self.timeline = TimelineWidget(st)
        self._panels.append(self.timeline)
        self.setCorner(Qt.BottomLeftCorner, Qt.BottomDockWidgetArea)
        self.setCorner(Qt.BottomRightCorner, Qt.BottomDockWidgetArea)
        tl_dock = self._dock("Timeline", self.timeline, Qt.BottomDockWidgetArea, "timeline")
        self.pose_panel = PosePanel(st, joint_reason=self.joint_reason())
        self._panels.append(self.pose_panel)
        self._dock("Pose", self.pose_panel, Qt.RightDockWidgetArea, "pose")
        self.display_panel = DisplayPanel(st, filter_reason=feature_reason("similarity"))
        self._panels.append(self.display_panel)
        self._dock("Display", self.display_panel, Qt.RightDockWidgetArea, "display")
        self.reg_panel = RegistrationPanel(st, tracking_reason=feature_reason("tracking"),
                                           mbmbt_reason=self.mbmbt_reason())
        self._panels.append(self.reg_panel)
        self._dock("Registration", self.reg_panel, Qt.RightDockWidgetArea, "registration")
        self.reg_panel.optimise_btn.clicked.connect(lambda: self._guard(self.optimise_instant))
        self.reg_panel.fwd_btn.clicked.connect(lambda: self._guard(self.track, "forward"))
        self.reg_panel.back_btn.clicked.connect(lambda: self._guard(self.track, "backward"))
        self.reg_panel.cancel_btn.clicked.connect(self.cancel_run)
        if self.enable_3d:
            try:
                from app.views.scene_view import SceneView
                self.scene_view = SceneView(st, res)
                self._panels.append(self.scene_view)
                self._dock("3D", self.scene_view, Qt.LeftDockWidgetArea, "scene3d")
            except Exception as exc:  # noqa: BLE001 - 3D is optional (no OpenGL)
                traceback.print_exc()
                self.info(f"3D view unavailable: {type(exc).__name__}: {exc}")
                self.scene_view = None
        try:
            from app.views.plots_view import PlotsView
            self.plots = PlotsView(st, res)
            self._panels.append(self.plots)
            pd = self._dock("Kinematics and ligaments", self.plots, Qt.BottomDockWidgetArea, "plots")
            self.splitDockWidget(pd, tl_dock, Qt.Vertical)
        except ImportError as exc:
            self.info(f"plots unavailable: {exc}")
        from app.workers import RegistrationRunner
        self.runner = RegistrationRunner(st, self)
        self.runner.progress.connect(self.reg_panel.set_progress)
        self.runner.finished.connect(self._run_finished)
        st.run_status_changed.connect(lambda *a: self._update_enabled())
        st.undo_changed.connect(self._update_enabled)
        st.dirty_changed.connect(lambda d: self.setWindowModified(d))
        self._update_enabled()
        for v in self.views:
            v.schedule()
        self._start_knee_model()

    # ================================================================= knee model (background)
    def _start_knee_model(self):
        """Build the knee model (ligaments) in a worker; plots and 3D update when ready."""
        from app.loading import knee_model_job, knee_model_reason
        st, res = self.state, self.resources
        if not self.build_knee_model or res.knee_model is not None or knee_model_reason(st, res):
            return
        from app.workers import GeneratorWorker
        res.shared["knee_model_status"] = "building the knee model in the background…"
        trial = st.trial
        poses = {b: st.poses_array(b) for b in ("femur", "tibia")}
        self.knee_worker = GeneratorWorker(lambda: knee_model_job(trial, res, poses))
        self.knee_worker.yielded.connect(self.set_knee_model)
        self.knee_worker.failed.connect(self._knee_model_failed)
        self.knee_worker.start()
        self.statusBar().showMessage("building the knee model (ligaments) in the background…", 5000)

    def _knee_model_failed(self, msg: str):
        if self.resources is not None:
            self.resources.shared["knee_model_status"] = f"the knee model could not be built: {msg}"
            if self.plots is not None:
                self.plots.recompute()
        self.info(f"knee model: {msg}")

    def set_knee_model(self, model):
        """Use a knee model (from the background job, or given by a script)."""
        if self.resources is None:
            return
        self.resources.shared["knee_model"] = model
        if self.plots is not None:
            self.plots.set_knee_model_ready()
        if self.scene_view is not None:
            self.scene_view.set_knee_model_ready()
        self.info("knee model ready: ligament lengths shown")

    # ================================================================= registration
    def _tracking_config(self):
        from core.registration.tracking import TrackingConfig
        cfg = TrackingConfig()
        opt = self.reg_panel.optimizer.currentText()
        if opt != cfg.optimizer:
            cfg = cfg.with_optimizer(opt)
        if self.reg_panel.speed.currentText() == "quick":
            from dataclasses import replace
            cfg = replace(cfg, levels=tuple(replace(lv, max_evals=max(20, (lv.max_evals or 200) // 4))
                                            for lv in cfg.levels))
        return cfg

    def _config_for_run(self):
        cfg = self.config_override or self._tracking_config()
        if self.runner.config is None or self.runner.config != cfg:
            self.runner.config = cfg
        return cfg

    def _prepare_run(self) -> bool:
        """Check registration is available and idle, and apply the panel's settings."""
        r = feature_reason("tracking")
        if r:
            raise InputError(f"registration not available: {r}")
        if self.runner.running:
            return False
        self._config_for_run()
        return True

    def optimise_instant(self):
        if self._prepare_run():
            self.runner.optimise_instant()

    def mbmbt_reason(self) -> str | None:
        r = feature_reason("tracking") or feature_reason("mbmbt") or feature_reason("mbmbt_model")
        if r:
            return r
        if self.state is not None and (len(self.state.camera_names) != 1
                                       or not {"femur", "tibia"} <= set(self.state.bone_names)):
            return "MbMBT needs a single-plane trial with a femur and a tibia"
        return None

    def track(self, direction: str):
        """Track forward/backward from the current instant with the panel's method.

        MbMBT runs over the whole trial (its third step fits curves over all
        instants), whatever the direction."""
        if not self._prepare_run():
            return
        if self.reg_panel.method.currentData() == "mbmbt":
            r = self.mbmbt_reason()
            if r:
                raise InputError(f"MbMBT not available: {r}")
            self.runner.track_mbmbt()
            return
        self.runner.track(direction)

    def cancel_run(self):
        if self.runner is not None:
            self.runner.cancel()

    def _run_finished(self, cancelled: bool, error: str):
        self._update_suspects()
        if error:
            self.error(error)
        else:
            n = len(self.state.suspect_indices()) if self.state is not None else 0
            self.info(("registration cancelled" if cancelled else "registration done")
                      + (f"; {n} suspect instant(s) to review (N)" if n else ""))

    # ================================================================= review
    def _update_suspects(self):
        if self.state is not None and self.state.run_status == RunStatus.IDLE:
            self._guard(self.state.update_suspects)

    def go_to_suspect(self, direction: int = +1):
        """Jump to the next / previous automatic suspect instant (score drop or pose jump)."""
        if self.state is None:
            return
        j = self.state.go_to_suspect(direction)
        if j is None:
            self.info("no suspect instants (scores and poses are smooth)")
        else:
            self.info(f"instant {j}: " + "; ".join(self.state.suspect_reasons(j)))

    # ================================================================= session
    def save_session(self, path=None, *, ask_path: bool = False, overwrite: bool | None = None):
        if self.state is None:
            return None
        p = Path(path) if path else self.session_path
        if p is None or ask_path:
            if not self.interactive and p is None:
                raise InputError("no session file name given")
            if self.interactive:
                start = str(p or Path(self.state.trial_path).with_name("session.kneetrack-session.json"))
                s, _ = QFileDialog.getSaveFileName(self, "Save session", start, "kneetrack session (*.json)")
                if not s:
                    return None
                p = Path(s)
                overwrite = True  # the file dialog already asked
        if overwrite is None:
            overwrite = (p == self.session_path) or not p.exists() or \
                self.ask("Overwrite?", f"{p} exists. Replace it?")
            if p.exists() and not overwrite:
                return None
        save_session(p, self.state, overwrite=bool(overwrite))
        self.session_path = p
        self.state._set_dirty(False)
        if self.journal is not None:
            self.journal.restart(p)
        self.info(f"session saved to {p}")
        return p

    # ================================================================= export
    def _export_dialog(self, kind: str):
        from app import exports
        st = self.state
        if kind in ("png", "mp4"):
            ext = "png" if kind == "png" else "mp4"
            p, _ = QFileDialog.getSaveFileName(self, f"Export overlay {ext.upper()}",
                                               str(Path(st.trial_path).with_name(f"overlay.{ext}")), f"*.{ext}")
            if not p:
                return
            fn = exports.export_overlay_png if kind == "png" else exports.export_overlay_mp4
            fn(self.renderer, p, overwrite=True)
            self.info(f"wrote {p}")
            return
        d = QFileDialog.getExistingDirectory(self, "Export folder", str(Path(st.trial_path).parent))
        if not d:
            return
        self.export(kind, d, background=kind != "tra")

    def export(self, kind: str, out_dir, *, force: bool | None = None, background: bool = False):
        """Export 'tra' | 'kinematics' | 'ligaments' into ``out_dir``.

        Existing files are replaced only with ``force`` or after asking.
        ``background``: run in a worker (the ligament export builds the knee
        model, seconds); the result arrives via ``export_finished(list, str)``.
        """
        from app import exports
        fn = {"tra": exports.export_tra, "kinematics": exports.export_kinematics,
              "ligaments": exports.export_ligaments}[kind]
        out = Path(out_dir)
        if force is None:
            names = {"tra": [f"{b}.tra" for b in self.state.bone_names],
                     "kinematics": ["kinematics.csv", "kinematics.mot"],
                     "ligaments": ["kinematics.csv", "kinematics.mot", "ligaments.csv"]}[kind]
            clash = [n for n in names if (out / n).exists()]
            force = bool(clash) and self.ask("Overwrite?", f"{out} already holds {', '.join(clash)}. Replace?")
            if clash and not force:
                raise OutputExistsError(f"{out}: would overwrite {', '.join(clash)}")
        state, res = self.state, self.resources
        if not background:
            files = fn(state, res, out, force=bool(force))
            self.info(f"exported {', '.join(Path(f).name for f in files)} to {out}")
            return files
        from app.workers import GeneratorWorker

        def job():
            yield fn(state, res, out, force=bool(force))

        w = GeneratorWorker(job, self)
        self._export_worker = w
        result = {}
        w.yielded.connect(lambda files: result.setdefault("files", files))
        w.failed.connect(lambda msg: result.setdefault("error", msg))

        def done(_cancelled):
            files, err = result.get("files", []), result.get("error", "")
            if err:
                self.error(err)
            else:
                self.info(f"exported {', '.join(Path(f).name for f in files)} to {out}")
            self._export_worker = None
            self.export_finished.emit(files, err)

        w.finished.connect(done)
        self.statusBar().showMessage(f"exporting {kind} to {out}…")
        w.start()
        return None

    # ================================================================= close
    def closeEvent(self, ev):
        if self.state is not None and self.state.dirty and self.interactive:
            r = QMessageBox.question(self, "Unsaved changes", "Save the session before closing?",
                                     QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel)
            if r == QMessageBox.Cancel:
                ev.ignore()
                return
            if r == QMessageBox.Save and self.save_session() is None:
                ev.ignore()
                return
            if r == QMessageBox.Discard:
                self.state._set_dirty(False)
        self.shutdown()
        super().closeEvent(ev)

    def shutdown(self):
        """Stop workers, close plotters, detach views (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            QApplication.instance().removeEventFilter(self._filter)
        except RuntimeError:
            pass
        self._teardown()
