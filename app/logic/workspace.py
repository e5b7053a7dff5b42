"""The GUI's logic without widgets (3D Slicer's Logic, napari's model side).

A :class:`Workspace` owns what the user works on — the
:class:`app.state.SessionState`, the trial's :class:`app.loading.Resources`,
the session file and the autosave journal — and carries out every command
that is not drawing: opening a trial, a session or the demo (with journal
recovery), saving, exports, edits bound to keys, the next run's
configuration, knee-model readiness and the status messages. It imports no
Qt; questions go through the ``ask(title, text) -> bool`` callback and
messages through the :attr:`Workspace.message` event, so a test sets the
model, calls a command and checks the result without a display.
"""
from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app import exports, loading
from app.demo_data import demo_init_dir, demo_trial_path
from app.logic import pose_entry
from app.logic.commands import command_reasons, joint_reason, mbmbt_reason, run_reason
from app.logic.keys import JOINT_DOFS, NUDGE_DOFS
from app.session import (
    Journal,
    apply_session,
    edit_records,
    journal_path_for,
    read_journal,
    read_session,
    save_session,
)
from app.state import RunStatus, SessionState, Signal
from core.errors import InputError, OutputExistsError
from core.io.autoscoper_cfg import (
    SIDECAR_SUFFIX,
    cfg_to_trial_dict,
    effective_cfg_options,
    read_autoscoper_cfg,
    write_cfg_options,
)
from core.io.trial import write_trial_toml
from core.knee.kinematics import (
    JointCoordinates,
    grood_suntay,
    relative_pose_from_joint,
)
from core.runs.config import RunConfig, load_run_config

__all__ = ["Workspace", "EXPORT_FILES"]

#: export kind -> the file names it writes (``{bone}`` per bone)
EXPORT_FILES = {"tra": ["{bone}.tra", "timeline.csv"], "kinematics": ["kinematics.csv", "kinematics.mot"],
                "ligaments": ["kinematics.csv", "kinematics.mot", "ligaments.csv"]}
_EXPORTERS = {"tra": exports.export_tra, "kinematics": exports.export_kinematics,
              "ligaments": exports.export_ligaments}


class Workspace:
    """The session being worked on and the commands on it.

    Parameters
    ----------
    journal_dir : where autosave journals live (default ``~/.local/state/kneetrack/journals``).
    ask : ``ask(title, text) -> bool`` for yes/no questions (default: always yes).
    steps : nudge step sizes applied to every opened trial (``translation_mm``, ...).

    Events: ``message(str)`` one-line status text; ``closing()`` before the
    current trial is replaced or closed; ``opened()`` after a trial is open.
    """

    def __init__(self, *, journal_dir=None, ask: Callable[[str, str], bool] | None = None,
                 steps: dict | None = None):
        self.journal_dir = journal_dir
        self.ask = ask or (lambda title, text: True)
        self.steps = dict(steps or {})
        self.state: SessionState | None = None
        self.resources: loading.Resources | None = None
        self.journal: Journal | None = None
        self.session_path: Path | None = None
        self.config_override: RunConfig | None = None  # replaces the panel's choice (scripts, tests)
        self.journal_sync = None   # callable(fd) fsyncing the journal elsewhere (the GUI: a background thread)
        self.message = Signal()
        self.closing = Signal()
        self.opened = Signal()

    # ------------------------------------------------------------------ open / close
    def open_path(self, path) -> bool:
        """Open a session (``*.json``) or a trial."""
        p = str(path)
        return self.open_session(p) if p.endswith(".json") else self.open_trial(p)

    def open_session(self, path) -> bool:
        doc = read_session(path)
        return self.open_trial(doc["trial"], session_doc=doc, session_path=Path(path))

    def open_demo(self) -> bool:
        """Open the built-in demo phantom (generated into the cache on first use)."""
        return self.open_trial(demo_trial_path(), init_dir=demo_init_dir())

    def open_trial(self, path, *, init_dir=None, session_doc=None, session_path=None,
                   recover: bool | None = None) -> bool:
        """Open a trial (optionally a session on it); offers to recover an autosave journal.

        Returns False when the user keeps the current unsaved session.
        """
        if not self.confirm_discard():
            return False
        init = init_dir if init_dir and Path(init_dir).is_dir() else None
        state, res = loading.open_trial(path, init_dir=init)
        self.close()
        self.state, self.resources = state, res
        for k, v in self.steps.items():
            setattr(state.steps, k, float(v))
        if session_doc is not None:
            apply_session(state, session_doc)
        self.session_path = Path(session_path) if session_path else None
        n_recovered = self._attach_journal(session_doc, recover)
        self.update_suspects()
        self.opened.emit()
        self.message.emit(self.opened_message(n_recovered))
        return True

    def _attach_journal(self, session_doc, recover: bool | None) -> int:
        """Start the autosave journal; replay an old one if the user wants. Returns the records replayed."""
        state = self.state
        jpath = journal_path_for(state.trial_path, self.journal_dir)
        header, recs = read_journal(jpath)
        edits = edit_records(recs)
        if not edits:
            recs = []
        want = False
        if recs:
            want = recover if recover is not None else self.ask(
                "Recover unsaved edits?",
                f"An autosave journal with {len(edits)} unsaved change(s) exists for this trial "
                f"(from {header.get('time_utc', '?')}). Recover them?")
            base = header.get("session")
            if want and base and Path(base).is_file() and session_doc is None:
                apply_session(state, read_session(base))
                self.session_path = Path(base)
            init = header.get("init")
            if want and init and state.init_dir is None and Path(init).is_dir() and session_doc is None:
                loading.load_init_dir(state, init)   # the edits were made on top of these
        self.journal = Journal(jpath, state, session_path=self.session_path, sync=self.journal_sync)
        if recs and want:
            for r in recs:
                state.apply_record(r)
            return len(edits)
        if recs:
            self.journal.restart(self.session_path)
        return 0

    def opened_message(self, n_recovered: int = 0) -> str:
        st, res = self.state, self.resources
        msg = (f"opened {st.trial_path}: {len(st.camera_names)} camera(s), {len(st.bone_names)} bone(s), "
               f"{st.n_instants} instants")
        if n_recovered:
            msg += f"; recovered {n_recovered} change(s) from the journal"
        if st.suspects:
            msg += f"; {len(st.suspect_indices())} suspect instant(s) to review (N)"
        if res.messages:
            msg += "; " + "; ".join(res.messages)
        return msg

    def window_title(self) -> str:
        if self.state is None:
            return "kneetrack"
        return (f"kneetrack — {Path(self.state.trial_path).parent.name}"
                + (f" — {self.session_path.name}" if self.session_path else ""))

    def confirm_discard(self) -> bool:
        """True if there is nothing unsaved, or the user agrees to discard it."""
        if self.state is None or not self.state.dirty:
            return True
        return self.ask("Unsaved changes", "Discard the unsaved changes of the current session?")

    def discard_changes(self) -> None:
        """Forget the unsaved changes (closing without saving: the journal is deleted on close)."""
        if self.state is not None:
            self.state._set_dirty(False)

    def close(self) -> None:
        """Close the current trial: a clean one deletes its journal, an unsaved one keeps it."""
        if self.state is not None:
            self.closing.emit()
        if self.journal is not None:
            self.journal.discard() if (self.state is not None and not self.state.dirty) else self.journal.detach()
            self.journal = None

    # ------------------------------------------------------------------ Autoscoper cfg
    @staticmethod
    def cfg_questions(cfg_path) -> dict:
        """What the cfg-options dialog shows: ``volumes`` (stems, cfg order), ``cameras`` (count) and
        ``options``: the effective options so far (the sidecar beside the cfg, if any)."""
        cfg_path, opts = effective_cfg_options(cfg_path)
        cfg = read_autoscoper_cfg(cfg_path, check_files=False)
        stems = [Path(v.path).name for v in cfg.volumes]
        return {"cfg": cfg_path, "volumes": stems, "cameras": len(cfg.cameras), "options": opts}

    @staticmethod
    def cfg_cache_dir() -> Path:
        """``$XDG_CACHE_HOME/kneetrack/cfg``: where the GUI keeps the answers given for a cfg, as a sidecar
        (the folder ``kneetrack gui --side ...`` writes its sidecars to)."""
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        return Path(base) / "kneetrack" / "cfg"

    def persist_cfg_answers(self, cfg_path, answers: dict) -> Path:
        """The sidecar (``NAME-<hash>.kneetrack.toml`` in :meth:`cfg_cache_dir`) of cfg ``cfg_path`` with the
        dialog's ``answers`` over its own sidecar's options (core's :func:`effective_cfg_options`, as the CLI)."""
        cfg, opts = effective_cfg_options(cfg_path, answers)
        opts = dict(opts, cfg=str(cfg))
        key = repr(sorted((k, repr(v)) for k, v in opts.items())).encode()
        out = self.cfg_cache_dir() / f"{cfg.stem}-{hashlib.sha1(key).hexdigest()[:10]}{SIDECAR_SUFFIX}"
        out.parent.mkdir(parents=True, exist_ok=True)
        return write_cfg_options(out, opts, overwrite=True)

    def open_cfg(self, cfg_path, answers: dict) -> bool:
        """Open an Autoscoper cfg with the answers to what it lacks (side, frame rate, roles, rescale)."""
        return self.open_trial(self.persist_cfg_answers(cfg_path, answers))

    def import_cfg(self, cfg_path, out_toml, *, overwrite: bool = False, answers: dict | None = None) -> Path:
        """Autoscoper .cfg -> trial.toml (atomic, no silent overwrite) -> open it. ``answers``: the
        cfg-options dialog's (over the sidecar beside the cfg)."""
        with warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")
            _cfg, opts = effective_cfg_options(cfg_path, answers or None)   # sidecar, then the answers
            d = cfg_to_trial_dict(read_autoscoper_cfg(cfg_path, check_files=True), Path(out_toml).parent,
                                  options=opts)
        try:
            p = write_trial_toml(out_toml, d["name"], d["side"], d["cameras"], d["bones"], overwrite=overwrite)
        except InputError:
            raise
        except ValueError as exc:
            raise InputError(f"{cfg_path}: {exc}") from None
        for w in warned:
            self.message.emit(str(w.message).splitlines()[0])
        self.open_trial(p)
        return p

    # ------------------------------------------------------------------ session file
    def save_session(self, path=None, *, overwrite: bool | None = None) -> Path | None:
        """Save to ``path`` (default: the current session file).

        ``overwrite`` None: replace the current session file silently, ask
        before replacing another. Returns the file, or None if not saved.
        """
        if self.state is None:
            return None
        p = Path(path) if path else self.session_path
        if p is None:
            raise InputError("no session file name given")
        if overwrite is None:
            overwrite = p == self.session_path or not p.exists() or self.ask("Overwrite?",
                                                                             f"{p} exists. Replace it?")
            if not overwrite:
                return None
        save_session(p, self.state, overwrite=bool(overwrite))
        self.session_path = p
        self.state._set_dirty(False)
        if self.journal is not None:
            self.journal.restart(p)
        self.message.emit(f"session saved to {p}")
        return p

    # ------------------------------------------------------------------ exports
    def export_force(self, kind: str, out_dir, force: bool | None = None) -> bool:
        """Whether an export may replace files: ``force`` if given, else ask about the clashes.

        Raises OutputExistsError when files would be replaced and the user says no.
        """
        if force is not None:
            return bool(force)
        out = Path(out_dir)
        names = [n.format(bone=b) for n in EXPORT_FILES[kind] for b in (self.state.bone_names if "{bone}" in n
                                                                       else [""])]
        clash = [n for n in names if (out / n).exists()]
        if clash and not self.ask("Overwrite?", f"{out} already holds {', '.join(clash)}. Replace?"):
            raise OutputExistsError(f"{out}: would overwrite {', '.join(clash)}")
        return bool(clash)

    def export(self, kind: str, out_dir, *, force: bool = False) -> list[Path]:
        """Write export ``kind`` ('tra' | 'kinematics' | 'ligaments') into ``out_dir``."""
        reason = command_reasons(self.state, self.resources)[f"export_{kind}"]
        if reason:
            raise InputError(f"cannot export {kind}: {reason}")
        return _EXPORTERS[kind](self.state, self.resources, Path(out_dir), force=force)

    def export_job(self, kind: str, out_dir, *, force: bool = False):
        """Generator for a worker: yields the exported files once."""
        yield self.export(kind, out_dir, force=force)

    def export_overlay(self, kind: str, renderer, path) -> Path:
        """The overlay of the current instant ('png') or of all instants ('mp4'), replacing ``path``
        (the file dialog asked)."""
        fn = exports.export_overlay_png if kind == "png" else exports.export_overlay_mp4
        p = fn(renderer, path, overwrite=True)
        self.message.emit(f"wrote {p}")
        return p

    def exported_message(self, files, out_dir) -> str:
        return f"exported {', '.join(Path(f).name for f in files)} to {out_dir}"

    # ------------------------------------------------------------------ edits
    def busy(self) -> bool:
        """True (and a message) while a registration runs: edits wait for it."""
        if self.state is not None and self.state.run_status != RunStatus.IDLE:
            self.message.emit("registration running: edits are disabled until it finishes or is cancelled")
            return True
        return False

    def nudge_key(self, dof: str, sign: int, *, coarse: bool = False) -> None:
        """One nudge step of key ``dof`` ('tx' … 'rz'): camera axes, or joint axes in joint mode."""
        st = self.state
        if st is None:       # allowed while a run goes on: the runner keeps what the user edits meanwhile
            return
        if st.joint_mode and st.active_bone == "tibia":
            self.joint_nudge(dof, sign, coarse=coarse)
        else:
            st.nudge(NUDGE_DOFS[dof], sign, coarse=coarse)

    def joint_nudge(self, dof: str, sign: int, *, coarse: bool = False) -> None:
        """Nudge the tibia by one step of a Grood–Suntay coordinate (femur fixed)."""
        st = self.state
        acs_f, acs_t = self.resources.acs["femur"], self.resources.acs["tibia"]
        T_world_from_femur = st.display_pose("femur")
        jc = grood_suntay(T_world_from_femur, st.display_pose("tibia"), acs_f, acs_t, st.side).as_array().copy()
        k, s = JOINT_DOFS[dof]
        step = st.steps.rotation_deg if k < 3 else st.steps.translation_mm
        jc[k] += sign * s * step * (st.steps.coarse_factor if coarse else 1.0)
        T_femur_from_tibia = relative_pose_from_joint(JointCoordinates.from_array(jc), acs_f, acs_t, st.side)
        st.set_pose_from_joint_delta(T_world_from_femur @ T_femur_from_tibia)

    def joint_reason(self) -> str | None:
        return None if self.state is None else joint_reason(self.state, self.resources)

    def toggle_joint_mode(self) -> None:
        r = self.joint_reason()
        if r:
            self.message.emit(f"no joint-coordinate nudges: {r}")
            return
        self.state.set_joint_mode(not self.state.joint_mode)
        if self.state.joint_mode:
            self.state.set_active_bone("tibia")

    def undo(self) -> None:
        if self.state is not None and not self.busy():
            self.state.undo()

    def redo(self) -> None:
        if self.state is not None and not self.busy():
            self.state.redo()

    def cycle_overlay(self) -> None:
        modes = ["blend", "edges", "off"]
        self.state.update_view(overlay_mode=modes[(modes.index(self.state.view.overlay_mode) + 1) % 3])

    def update_suspects(self) -> None:
        """Recompute the automatic suspects (not while a run is writing poses)."""
        if self.state is not None and self.state.run_status == RunStatus.IDLE:
            self.state.update_suspects()

    def go_to_suspect(self, direction: int = +1) -> None:
        """Jump to the next / previous automatic suspect instant (score drop or pose jump)."""
        if self.state is None:
            return
        j = self.state.go_to_suspect(direction)
        if j is None:
            self.message.emit("no suspect instants (scores and poses are smooth)")
        else:
            self.message.emit(f"instant {j}: " + "; ".join(self.state.suspect_reasons(j)))

    def state_action(self, name: str) -> Callable | None:
        """The state-only command bound to key action ``name`` (None if it is not one)."""
        st = self.state
        return {"next_instant": lambda: st.step_current(+1), "previous_instant": lambda: st.step_current(-1),
                "first_instant": lambda: st.set_current(0), "last_instant": lambda: st.set_current(st.n_instants - 1),
                "next_bone": st.cycle_active_bone, "next_camera": st.cycle_nudge_camera,
                "joint_mode": self.toggle_joint_mode, "keyframe": st.toggle_keyframe, "flag": st.toggle_flag,
                "next_suspect": lambda: self.go_to_suspect(+1), "previous_suspect": lambda: self.go_to_suspect(-1),
                "undo": self.undo, "redo": self.redo, "overlay_mode": self.cycle_overlay,
                "copy_pose": self.copy_pose, "paste_pose": self.paste_pose,
                "interpolate": self.interpolate}.get(name)

    # ------------------------------------------------------------------ typed poses, copy / paste, interpolation
    def typed_values(self, bone: str, frame: str) -> np.ndarray:
        """(6,) values of ``bone`` at the current instant in ``frame`` (a camera name, or 'joint' for the
        tibia's Grood–Suntay coordinates): :mod:`app.logic.pose_entry`."""
        st = self.state
        if frame == "joint":
            r = self.joint_reason()
            if r:
                raise InputError(f"no joint coordinates: {r}")
            return pose_entry.joint_values(st.display_pose("femur"), st.display_pose("tibia"),
                                           self.resources.acs["femur"], self.resources.acs["tibia"], st.side)
        if frame not in st.cameras:
            raise InputError(f"no camera named {frame!r}")
        return pose_entry.camera_values(st.display_pose(bone), st.centres_model_mm[bone], st.cameras[frame])

    def set_typed_values(self, bone: str, frame: str, values) -> np.ndarray:
        """Set ``bone``'s pose at the current instant from typed values (one undo step); returns the pose.
        ``frame == 'joint'`` moves the tibia (the femur stays)."""
        st = self.state
        if frame == "joint":
            r = self.joint_reason()
            if r:
                raise InputError(f"no joint coordinates: {r}")
            bone = "tibia"
            T = pose_entry.tibia_pose_from_joint_values(values, st.display_pose("femur"), self.resources.acs["femur"],
                                                        self.resources.acs["tibia"], st.side)
        else:
            if frame not in st.cameras:
                raise InputError(f"no camera named {frame!r}")
            T = pose_entry.pose_from_camera_values(values, st.centres_model_mm[bone], st.cameras[frame])
        st.set_pose(bone, st.current_index, T, label="typed pose")
        return T

    def copy_pose(self) -> None:
        if self.state is not None:
            self.state.copy_poses()
            self.message.emit(f"copied the poses of instant {self.state.current_index}")

    def paste_pose(self) -> None:
        st = self.state
        if st is None:
            return
        if not st.clipboard:
            self.message.emit("nothing to paste: copy a pose first (Ctrl+C)")
            return
        names = st.paste_poses()
        self.message.emit(f"pasted {', '.join(names)} at instant {st.current_index}")

    def interpolate(self) -> int:
        """Fill the untracked instants between keyframes (Edit > Interpolate between keyframes)."""
        st = self.state
        if st is None:
            return 0
        if len(st.keyframes) < 2:
            self.message.emit("interpolation needs at least two keyframes (M sets one)")
            return 0
        n = st.interpolate_keyframes()
        self.message.emit(f"interpolated {n} pose(s) between {len(st.keyframes)} keyframes")
        return n

    def place_bone(self, bone: str, clicks) -> np.ndarray:
        """Move ``bone`` at the current instant so that its centre is under the clicks
        ((camera, (u, v)) pairs, the ``core.geometry.camera.Camera`` of the image clicked); one undo step."""
        st = self.state
        T = pose_entry.place_centre_from_clicks(st.display_pose(bone), st.centres_model_mm[bone], clicks)
        st.set_pose(bone, st.current_index, T, label="place bone")
        return T

    def load_results(self, folder) -> list[str]:
        """Load a tracking output folder (``<bone>.tra`` + ``timeline.csv``) into the open trial as results."""
        st = self.state
        if st is None:
            raise InputError("open a trial first")
        d = Path(folder)
        if not any((d / f"{b}.tra").is_file() for b in st.bone_names):
            raise InputError(f"{d}: no <bone>.tra of this trial's bones ({', '.join(st.bone_names)})")
        got = loading.load_init_dir(st, d)
        st._set_dirty(True)
        self.update_suspects()
        self.message.emit(f"loaded {', '.join(got)} from {d}")
        return got

    # ------------------------------------------------------------------ registration
    def run_config(self, preset: str = "normal", optimizer: str | None = None) -> RunConfig:
        """The next run's configuration: packaged defaults, the Budget ``preset``, the ``optimizer``
        (``config_override`` replaces all three)."""
        if self.config_override is not None:
            return self.config_override
        return load_run_config(preset=preset, optimizer=optimizer)

    def check_run(self, method: str = "single") -> None:
        """Raise InputError when a ``method`` ('single' | 'mbmbt') run cannot start on this trial."""
        if self.state is None:
            raise InputError("open a trial first")
        r = run_reason(self.state) or (mbmbt_reason(self.state) if method == "mbmbt" else None)
        if r:
            raise InputError(f"cannot register: {r}")

    def run_finished_message(self, cancelled: bool) -> str:
        n = len(self.state.suspect_indices()) if self.state is not None else 0
        return (("registration cancelled" if cancelled else "registration done")
                + (f"; {n} suspect instant(s) to review (N)" if n else ""))

    # ------------------------------------------------------------------ knee model
    def knee_model_job(self):
        """A generator factory building the trial's knee model (for a worker), or None when
        it is built already or this trial cannot have one."""
        st, res = self.state, self.resources
        if st is None or res.knee_model is not None or loading.knee_model_reason(st, res):
            return None
        res.shared["knee_model_status"] = "building the knee model in the background…"
        trial = st.trial
        poses = {b: st.poses_array(b) for b in ("femur", "tibia")}
        return lambda: loading.knee_model_job(trial, res, poses)

    def set_knee_model(self, model) -> bool:
        """Use a knee model (from the worker, or a script). False if no trial is open."""
        if self.resources is None:
            return False
        self.resources.shared["knee_model"] = model
        self.message.emit("knee model ready: ligament lengths shown")
        return True

    def knee_model_failed(self, msg: str) -> None:
        if self.resources is not None:
            self.resources.shared["knee_model_status"] = f"the knee model could not be built: {msg}"
        self.message.emit(f"knee model: {msg}")

    def reasons(self) -> dict[str, str | None]:
        """:func:`app.logic.commands.command_reasons` of the current session."""
        return command_reasons(self.state, self.resources)

    def mbmbt_reason(self) -> str | None:
        return mbmbt_reason(self.state)

