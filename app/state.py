"""Qt-free session model of the review/correction GUI (napari-style evented model).

The :class:`SessionState` holds everything the user works on: the trial, one
pose ``T_world_from_model`` per bone per timeline instant (NaN where there is
none), a score and a status per bone per instant, flags, keyframes, the
current instant, the active bone, nudge step sizes, view settings, the undo
and redo stacks and the registration run status. Views and widgets subscribe
to its :class:`Signal` events; the model never imports Qt.

Every mutation also emits :attr:`SessionState.recorded` with a small
JSON-serialisable record (final values, not deltas), which the autosave
journal (``app/session.py``) appends to disk and can replay with
:meth:`SessionState.apply_record`.
"""
from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable

import numpy as np

from core.analysis.confidence import COLUMNS as CONFIDENCE_COLUMNS
from core.analysis.review import ReviewConfig, suspect_instants
from core.errors import InputError
from core.geometry.transforms import invert, perturb_about

__all__ = ["Signal", "InstantStatus", "RunStatus", "ViewSettings", "CameraDisplay", "StepSizes",
           "SessionState", "BONE_COLOURS_RGB", "STATUS_RANK"]

#: Default overlay colour per bone (RGB 0-255), then a cycle for other bones.
BONE_COLOURS_RGB = {"femur": (255, 170, 0), "tibia": (0, 200, 255)}
_CYCLE_RGB = [(255, 80, 200), (120, 255, 80), (255, 255, 80), (160, 120, 255)]


class Signal:
    """Minimal synchronous event: ``connect(cb)``, ``disconnect(cb)``, ``emit(*args)``."""

    def __init__(self):
        self._callbacks: list[Callable] = []

    def connect(self, cb: Callable) -> Callable:
        if cb not in self._callbacks:
            self._callbacks.append(cb)
        return cb

    def disconnect(self, cb: Callable | None = None) -> None:
        if cb is None:
            self._callbacks.clear()
        elif cb in self._callbacks:
            self._callbacks.remove(cb)

    def emit(self, *args) -> None:
        for cb in list(self._callbacks):
            cb(*args)


class InstantStatus(enum.IntEnum):
    """Status of an instant (and of a bone at an instant); higher wins when aggregating."""
    UNTRACKED = 0
    AUTOMATIC = 1
    EDITED = 2      # edited by hand
    FLAGGED = 3     # flagged as suspect by the user (per instant only)
    INTERPOLATED = 4  # filled between keyframes (Edit > Interpolate), not registered


#: aggregation rank of a status over the bones of an instant (the highest wins)
STATUS_RANK = {InstantStatus.UNTRACKED: 0, InstantStatus.INTERPOLATED: 1, InstantStatus.AUTOMATIC: 2,
               InstantStatus.EDITED: 3, InstantStatus.FLAGGED: 4}


class RunStatus(enum.Enum):
    """Background registration status (3D Slicer style)."""
    IDLE = "idle"
    RUNNING = "running"
    CANCELLING = "cancelling"


@dataclass
class StepSizes:
    """Keyboard nudge step sizes; ``coarse_factor`` applies with Shift."""
    translation_mm: float = 0.5
    rotation_deg: float = 0.5
    coarse_factor: float = 5.0


@dataclass
class ViewSettings:
    """How radiographs and overlays are drawn.

    overlay_mode : 'blend' (DRR tinted in the bone colour) | 'edges' (DRR edges only) | 'off'.
    image_filter : 'raw' (the radiograph as stored) | 'similarity' (the image the
        similarity metric scores: ``core.registration.similarity.prepare_fixed(...).image``).
    """
    overlay_mode: str = "blend"
    overlay_opacity: float = 0.5
    contrast: float = 1.0
    brightness: float = 0.0
    image_filter: str = "raw"
    show_3d: bool = True
    #: width of the 'edges' overlay lines in screen pixels, whatever the zoom
    edge_width_px: float = 2.0
    #: camera name -> :class:`CameraDisplay` fields (window/level, gamma, CLAHE): display only
    cameras: dict = field(default_factory=dict)
    #: during a run, show each newly tracked instant (off: the user scrubs freely)
    follow_tracker: bool = False
    #: show the image the similarity scores as an inset in each view's corner, beside the radiograph
    scored_inset: bool = False
    #: interleaved biplane (AIMT): a view whose camera did not image the instant shows that camera's image
    #: interpolated from its neighbouring frames, labelled (set by the Registration panel's method 'aimt')
    interpolated_views: bool = False


@dataclass
class CameraDisplay:
    """Display mapping of one camera's radiograph (never changes what is scored).

    The stored image x in [0, 1] is shown as ``((clahe(x) - (level - window / 2)) / window) ** gamma``,
    clipped to [0, 1]; ``clahe``: OpenCV contrast-limited adaptive histogram equalisation
    (``clahe_clip`` clip limit, 8 x 8 tiles) before the window.
    """
    window: float = 1.0
    level: float = 0.5
    gamma: float = 1.0
    clahe: bool = False
    clahe_clip: float = 2.0


class SessionState:
    """The session model.

    Parameters
    ----------
    bone_names : bones in trial order.
    camera_names : cameras in trial order.
    times_s : (N,) instant times, s.
    trial : optional loaded ``core.io.trial.Trial`` (duck-typed; the state only
        stores it so that views, workers and exports can reach it).
    centres_model_mm : bone name -> (3,) rotation centre for nudges, model mm.
    cameras : camera name -> ``core.geometry.camera.Camera``.
    camera_frames : camera name -> (N,) frame index or -1.
    side : 'right' | 'left'.
    """

    def __init__(self, bone_names, camera_names, times_s, *, trial=None,
                 centres_model_mm: dict | None = None, cameras: dict | None = None,
                 camera_frames: dict | None = None, side: str = "right", trial_path: str | None = None):
        self.trial = trial
        self.trial_path = trial_path
        self.side = side
        self.bone_names = list(bone_names)
        self.camera_names = list(camera_names)
        self.times_s = np.asarray(times_s, dtype=float).reshape(-1)
        N = len(self.times_s)
        self.cameras = dict(cameras or {})
        self.camera_frames = {k: np.asarray(v, dtype=np.int64) for k, v in (camera_frames or {}).items()}
        if not self.camera_frames:
            self.camera_frames = {c: np.arange(N) for c in self.camera_names}
        self.centres_model_mm = {b: np.zeros(3) for b in self.bone_names}
        for b, c in (centres_model_mm or {}).items():
            self.centres_model_mm[b] = np.asarray(c, dtype=float).reshape(3)
        self.poses = {b: np.full((N, 4, 4), np.nan) for b in self.bone_names}
        self.scores = {b: np.full(N, np.nan) for b in self.bone_names}
        self.status = {b: np.zeros(N, dtype=np.int8) for b in self.bone_names}
        self.flagged = np.zeros(N, dtype=bool)
        self.keyframes: set[int] = set()
        self.current_index = 0
        self.active_bone = self.bone_names[0] if self.bone_names else ""
        self.nudge_camera = self.camera_names[0] if self.camera_names else ""
        self.joint_mode = False
        self.steps = StepSizes()
        self.view = ViewSettings()
        self.colours_rgb = {b: BONE_COLOURS_RGB.get(b, _CYCLE_RGB[i % len(_CYCLE_RGB)])
                            for i, b in enumerate(self.bone_names)}
        self.run_status = RunStatus.IDLE
        self.run_message = ""
        self.init_dir: str | None = None       # the folder initial guesses / results were loaded from
        self.clipboard: dict[str, np.ndarray] = {}   # bone -> T_world_from_model copied (Ctrl+C)
        self.dirty = False
        self._undo: list[dict] = []
        self._redo: list[dict] = []
        self._group: dict | None = None
        self._default_pose: dict[str, np.ndarray] = {}
        # events
        self.current_changed = Signal()      # (index)
        self.poses_changed = Signal()        # (bone, index)
        self.status_changed = Signal()       # (index)
        self.keyframes_changed = Signal()    # ()
        self.active_changed = Signal()       # ()  active bone / nudge camera / joint mode
        self.settings_changed = Signal()     # ()  view settings or steps
        self.run_status_changed = Signal()   # (RunStatus, message)
        self.undo_changed = Signal()         # ()
        self.recorded = Signal()             # (record dict) for the autosave journal
        self.dirty_changed = Signal()        # (bool)
        self.suspects_changed = Signal()     # ()
        self.suspects: list = []             # core.analysis.review.Suspect, sorted by instant
        self.confidence_changed = Signal()   # (index)
        # bone -> core.analysis.confidence.COLUMNS name -> (N,) float (NaN = not computed); filled by runs
        self.confidence: dict[str, dict[str, np.ndarray]] = {}

    # ------------------------------------------------------------------ basics
    @property
    def n_instants(self) -> int:
        return int(len(self.times_s))

    def cameras_at(self, i: int) -> list[str]:
        """Cameras that imaged instant ``i``."""
        return [c for c in self.camera_names if self.camera_frames[c][i] >= 0]

    def set_current(self, index: int) -> None:
        i = int(np.clip(index, 0, max(self.n_instants - 1, 0)))
        if i != self.current_index:
            self.current_index = i
            self.current_changed.emit(i)
            self.recorded.emit({"op": "current", "index": i})

    def step_current(self, delta: int) -> None:
        self.set_current(self.current_index + int(delta))

    def set_active_bone(self, bone: str) -> None:
        if bone not in self.bone_names:
            raise KeyError(bone)
        if bone != self.active_bone:
            self.active_bone = bone
            self.active_changed.emit()

    def cycle_active_bone(self) -> None:
        if self.bone_names:
            k = self.bone_names.index(self.active_bone)
            self.set_active_bone(self.bone_names[(k + 1) % len(self.bone_names)])

    def set_nudge_camera(self, cam: str) -> None:
        if cam in self.camera_names and cam != self.nudge_camera:
            self.nudge_camera = cam
            self.active_changed.emit()

    def cycle_nudge_camera(self) -> None:
        if self.camera_names:
            k = self.camera_names.index(self.nudge_camera)
            self.set_nudge_camera(self.camera_names[(k + 1) % len(self.camera_names)])

    def set_joint_mode(self, on: bool) -> None:
        if bool(on) != self.joint_mode:
            self.joint_mode = bool(on)
            self.active_changed.emit()

    def update_view(self, **kw) -> None:
        """Change view settings (``overlay_mode='edges'``, ``contrast=1.5``, ...)."""
        for k, v in kw.items():
            if not hasattr(self.view, k):
                raise AttributeError(f"no view setting {k!r}")
            setattr(self.view, k, v)
        self.settings_changed.emit()

    def camera_display(self, cam: str) -> CameraDisplay:
        """The display mapping of camera ``cam`` (defaults where none was set)."""
        d = self.view.cameras.get(cam) or {}
        names = {f.name for f in fields(CameraDisplay)}
        return CameraDisplay(**{k: v for k, v in d.items() if k in names})

    def update_camera_display(self, cam: str, **kw) -> None:
        """Change one camera's display mapping (``window=0.4``, ``gamma=0.7``, ``clahe=True``, ...)."""
        cur = asdict(self.camera_display(cam))
        for k, v in kw.items():
            if k not in cur:
                raise AttributeError(f"no display setting {k!r}")
            cur[k] = bool(v) if k == "clahe" else float(v)
        self.view.cameras = {**self.view.cameras, cam: cur}
        self.recorded.emit({"op": "display", "camera": cam, "settings": cur})
        self.settings_changed.emit()

    def update_steps(self, **kw) -> None:
        for k, v in kw.items():
            if not hasattr(self.steps, k):
                raise AttributeError(f"no step setting {k!r}")
            setattr(self.steps, k, float(v))
        self.settings_changed.emit()

    def _set_dirty(self, on: bool = True) -> None:
        if on != self.dirty:
            self.dirty = on
            self.dirty_changed.emit(on)

    # ------------------------------------------------------------------ poses
    def has_pose(self, bone: str, i: int) -> bool:
        return bool(np.all(np.isfinite(self.poses[bone][i])))

    def pose(self, bone: str, i: int | None = None) -> np.ndarray | None:
        """Stored pose at instant ``i`` (default current), or None."""
        i = self.current_index if i is None else int(i)
        P = self.poses[bone][i]
        return P.copy() if np.all(np.isfinite(P)) else None

    def set_default_pose(self, bone: str, T: np.ndarray) -> None:
        """Pose shown where a bone has no pose anywhere (e.g. centred in the views)."""
        self._default_pose[bone] = np.asarray(T, dtype=float).copy()

    def display_pose(self, bone: str, i: int | None = None) -> np.ndarray:
        """Pose to draw at instant ``i``: the stored one, else the nearest earlier
        one, else the nearest later one, else the default pose."""
        i = self.current_index if i is None else int(i)
        P = self.poses[bone]
        ok = np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)
        if ok[i]:
            return P[i].copy()
        before = np.flatnonzero(ok[:i])
        if len(before):
            return P[before[-1]].copy()
        after = np.flatnonzero(ok[i:])
        if len(after):
            return P[i + after[0]].copy()
        return self._default_pose.get(bone, np.eye(4)).copy()

    def display_poses(self, i: int | None = None) -> dict[str, np.ndarray]:
        return {b: self.display_pose(b, i) for b in self.bone_names}

    def centre_world_mm(self, bone: str, i: int | None = None) -> np.ndarray:
        T = self.display_pose(bone, i)
        return T[:3, :3] @ self.centres_model_mm[bone] + T[:3, 3]

    def set_pose(self, bone: str, i: int, T: np.ndarray | None, *,
                 status: InstantStatus | int = InstantStatus.EDITED,
                 score: float | None = None, undoable: bool = True, label: str = "edit") -> None:
        """Store a pose (None clears it) and record it for undo and the journal."""
        i = int(i)
        before = (self.pose(bone, i), int(self.status[bone][i]), float(self.scores[bone][i]))
        T_new = None if T is None else np.asarray(T, dtype=float).reshape(4, 4).copy()
        st = int(InstantStatus.UNTRACKED) if T_new is None else int(status)
        sc = float("nan") if score is None else float(score)
        if score is None and T_new is not None and st == InstantStatus.EDITED:
            sc = float("nan")  # a hand edit invalidates the old score
        after = (T_new, st, sc)
        self._write(bone, i, after)
        if undoable:
            change = (bone, i, before, after)
            if self._group is not None:
                self._group["changes"].append(change)
            else:
                self._push_undo({"label": label, "changes": [change]})
        self._set_dirty(True)

    def _write(self, bone: str, i: int, value) -> None:
        T, st, sc = value
        if bone in self.confidence:            # the pose changed: its confidence figures no longer hold
            for col in self.confidence[bone].values():
                col[i] = np.nan
        self.poses[bone][i] = np.nan if T is None else T
        self.status[bone][i] = st
        self.scores[bone][i] = sc
        self.recorded.emit({"op": "pose", "bone": bone, "index": i,
                            "T": None if T is None else [float(x) for x in T.reshape(16)],
                            "status": int(st), "score": None if not np.isfinite(sc) else float(sc)})
        self.poses_changed.emit(bone, i)
        self.status_changed.emit(i)

    # ------------------------------------------------------------------ nudges
    def nudge(self, dof: int, sign: float, *, coarse: bool = False, bone: str | None = None,
              camera: str | None = None) -> np.ndarray:
        """Nudge the active bone at the current instant by one step.

        ``dof`` 0..2 = translation along the nudge camera's x (right), y (down), z
        (away from the source); 3..5 = rotation about those axes through the bone
        centre. Returns the new pose.
        """
        bone = bone or self.active_bone
        step = self.steps.translation_mm if dof < 3 else self.steps.rotation_deg
        if coarse:
            step *= self.steps.coarse_factor
        delta = np.zeros(6)
        delta[dof] = float(sign) * step
        return self.nudge_by(delta, bone=bone, camera=camera)

    def nudge_by(self, delta6, *, bone: str | None = None, camera: str | None = None,
                 label: str = "nudge") -> np.ndarray:
        """Apply ``delta6`` = [t_mm(3), rotvec_deg(3)] in the camera axes about the bone centre."""
        bone = bone or self.active_bone
        cam_name = camera or self.nudge_camera
        cam = self.cameras.get(cam_name)
        R_world_from_cam = np.eye(3) if cam is None else cam.R.T
        i = self.current_index
        T = self.display_pose(bone, i)
        c = self.centre_world_mm(bone, i)
        T_new = perturb_about(T, delta6, c, R_world_from_cam)
        self.set_pose(bone, i, T_new, status=InstantStatus.EDITED, label=label)
        return T_new

    def set_pose_from_joint_delta(self, T_world_from_tibia_new: np.ndarray, label: str = "joint nudge") -> None:
        """Store a tibia pose computed by a joint-coordinate nudge (see main window)."""
        self.set_pose("tibia", self.current_index, T_world_from_tibia_new, label=label)

    def relative_pose(self, bone_to: str, bone_from: str, i: int | None = None) -> np.ndarray:
        """``T_<to>_from_<from>`` at instant ``i`` from display poses."""
        return invert(self.display_pose(bone_to, i)) @ self.display_pose(bone_from, i)

    # ------------------------------------------------------------------ flags / keyframes
    def instant_status(self, i: int) -> InstantStatus:
        if self.flagged[i]:
            return InstantStatus.FLAGGED
        if not self.bone_names:
            return InstantStatus.UNTRACKED
        return max((InstantStatus(int(self.status[b][i])) for b in self.bone_names), key=STATUS_RANK.get)

    def instant_statuses(self) -> np.ndarray:
        """(N,) int8 aggregated status per instant."""
        if not self.bone_names:
            s = np.zeros(self.n_instants, dtype=np.int8)
        else:
            rank = np.zeros(max(int(x) for x in InstantStatus) + 1, np.int8)
            for st_, r in STATUS_RANK.items():
                rank[int(st_)] = r
            by_rank = np.array(sorted(InstantStatus, key=lambda x: STATUS_RANK[x]), np.int8)
            S = np.stack([self.status[b] for b in self.bone_names]).astype(np.int64)
            s = by_rank[np.max(rank[S], axis=0)].astype(np.int8)
        s[self.flagged] = int(InstantStatus.FLAGGED)
        return s

    def instant_scores(self) -> np.ndarray:
        """(N,) mean score over bones (NaN where none)."""
        if not self.bone_names:
            return np.full(self.n_instants, np.nan)
        S = np.stack([self.scores[b] for b in self.bone_names])
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(S)
            n = ok.sum(axis=0)
            tot = np.where(ok, S, 0.0).sum(axis=0)
            return np.where(n > 0, tot / np.maximum(n, 1), np.nan)

    # ------------------------------------------------------------------ confidence
    def set_confidence(self, i: int, by_bone: dict, config=None) -> None:
        """Store instant ``i``'s confidence figures: bone -> :class:`core.analysis.confidence.InstantConfidence`.

        ``flagged`` is set where :class:`core.analysis.review.ReviewConfig` (``config``) finds a reason.
        """
        rc = config or ReviewConfig()
        i = int(i)
        for b, conf in by_bone.items():
            if b not in self.poses:
                continue
            cols = self.confidence.setdefault(b, {c: np.full(self.n_instants, np.nan) for c in CONFIDENCE_COLUMNS})
            for c, v in conf.values(flagged=bool(rc.confidence_reasons(conf))).items():
                cols[c][i] = v
        self.confidence_changed.emit(i)

    def load_confidence_columns(self, columns: dict, config=None) -> list[str]:
        """Take the confidence figures of a ``timeline.csv`` (column name -> (N,)); returns the bones found.

        Columns ``<figure>_<bone>`` (:data:`core.analysis.confidence.COLUMNS`) of this state's bones;
        ``flagged`` is decided again with ``config`` (:class:`core.analysis.review.ReviewConfig`), as
        :meth:`set_confidence` does.
        """
        rc = config or ReviewConfig()
        found = []
        for b in self.bone_names:
            if f"sigma_ray_mm_{b}" not in columns:
                continue
            cols = {c: np.full(self.n_instants, np.nan) for c in CONFIDENCE_COLUMNS}
            for c in CONFIDENCE_COLUMNS:
                v = np.asarray(columns.get(f"{c}_{b}", np.full(self.n_instants, np.nan)), float)
                n = min(len(v), self.n_instants)
                cols[c][:n] = v[:n]
            for i in np.flatnonzero(np.isfinite(cols["sigma_ray_mm"])):
                cols["flagged"][i] = float(bool(rc.confidence_reasons({c: cols[c][i] for c in cols})))
            self.confidence[b] = cols
            found.append(b)
        if found:
            self.confidence_changed.emit(self.current_index)
        return found

    def confidence_flags(self) -> np.ndarray:
        """(N,) bool: instants where the confidence figures of some bone flag them."""
        out = np.zeros(self.n_instants, dtype=bool)
        for cols in self.confidence.values():
            out |= cols["flagged"] == 1.0
        return out

    def confidence_text(self, i: int | None = None) -> str:
        """One line per bone of instant ``i``'s confidence figures ('' when none were computed)."""
        i = self.current_index if i is None else int(i)
        lines = []
        for b, cols in self.confidence.items():
            if np.isnan(cols["sigma_ray_mm"][i]):
                continue
            rot = max(cols[k][i] for k in ("sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg", "sigma_long_deg"))
            amb = (f", ambiguous: another pose {cols['alt_offset_mm'][i]:.0f} mm away scores within "
                   f"{max(cols['alt_gap'][i], 0.0):.3f}" if cols["ambiguous"][i] == 1.0 else "")
            lines.append(f"{b}: +/-{cols['sigma_ray_mm'][i]:.1f} mm along the ray, +/-{rot:.1f} deg{amb}"
                         + (" (flagged)" if cols["flagged"][i] == 1.0 else ""))
        return "\n".join(lines)

    # ------------------------------------------------------------------ suspects
    def update_suspects(self, config=None) -> list:
        """Recompute :attr:`suspects` (:func:`core.analysis.review.suspect_instants`) from the stored poses,
        scores and confidence figures."""
        self.suspects = suspect_instants(self.scores, self.poses, self.centres_model_mm, config,
                                         confidence=self.confidence)
        self.suspects_changed.emit()
        return self.suspects

    def suspect_indices(self) -> list[int]:
        """Sorted instants with at least one suspect bone."""
        return sorted({s.index for s in self.suspects})

    def suspect_reasons(self, i: int | None = None) -> list[str]:
        """'bone: reason' lines for instant ``i`` (default: the current one)."""
        i = self.current_index if i is None else int(i)
        return [f"{s.bone}: {s.reason}" for s in self.suspects if s.index == i]

    def go_to_suspect(self, direction: int = +1) -> int | None:
        """Move to the next (``+1``) or previous (``-1``) suspect instant, wrapping; None if there is none."""
        idx = self.suspect_indices()
        if not idx:
            return None
        i = self.current_index
        after = [j for j in idx if (j > i if direction > 0 else j < i)]
        j = (after[0] if direction > 0 else after[-1]) if after else (idx[0] if direction > 0 else idx[-1])
        self.set_current(j)
        return j

    def set_flag(self, i: int, on: bool) -> None:
        i = int(i)
        if bool(self.flagged[i]) == bool(on):
            return
        self._push_undo({"label": "flag", "changes": [("__flag__", i, bool(self.flagged[i]), bool(on))]})
        self._apply_flag(i, bool(on))
        self._set_dirty(True)

    def toggle_flag(self, i: int | None = None) -> None:
        i = self.current_index if i is None else i
        self.set_flag(i, not self.flagged[i])

    def _apply_flag(self, i: int, on: bool) -> None:
        self.flagged[i] = on
        self.recorded.emit({"op": "flag", "index": i, "on": on})
        self.status_changed.emit(i)

    def set_keyframe(self, i: int, on: bool) -> None:
        i = int(i)
        if (i in self.keyframes) == bool(on):
            return
        self._push_undo({"label": "keyframe", "changes": [("__key__", i, i in self.keyframes, bool(on))]})
        self._apply_keyframe(i, bool(on))
        self._set_dirty(True)

    def toggle_keyframe(self, i: int | None = None) -> None:
        """Toggle a keyframe; setting one also fixes the displayed pose of every
        bone that has none there (one undo step)."""
        i = self.current_index if i is None else i
        self.begin_group("keyframe")
        if i not in self.keyframes:
            for b in self.bone_names:
                if not self.has_pose(b, i):
                    self.set_pose(b, i, self.display_pose(b, i), status=InstantStatus.EDITED)
        self.set_keyframe(i, i not in self.keyframes)
        self.end_group()

    def _apply_keyframe(self, i: int, on: bool) -> None:
        if on:
            self.keyframes.add(i)
        else:
            self.keyframes.discard(i)
        self.recorded.emit({"op": "keyframe", "index": i, "on": on})
        self.keyframes_changed.emit()
        self.status_changed.emit(i)

    # ------------------------------------------------------------------ undo / redo
    def begin_group(self, label: str) -> None:
        if self._group is None:
            self._group = {"label": label, "changes": []}

    def end_group(self) -> None:
        g, self._group = self._group, None
        if g and g["changes"]:
            self._push_undo(g)

    def _push_undo(self, cmd: dict) -> None:
        if self._group is not None and cmd is not self._group:
            self._group["changes"].extend(cmd["changes"])
            return
        self._undo.append(cmd)
        self._redo.clear()
        self.undo_changed.emit()

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo_label(self) -> str:
        return self._undo[-1]["label"] if self._undo else ""

    def redo_label(self) -> str:
        return self._redo[-1]["label"] if self._redo else ""

    def _apply_change(self, change, use_after: bool) -> None:
        key, i, before, after = change
        value = after if use_after else before
        if key == "__flag__":
            self._apply_flag(i, value)
        elif key == "__key__":
            self._apply_keyframe(i, value)
        else:
            T, st, sc = value
            self._write(key, i, (None if T is None else T.copy(), st, sc))

    def undo(self) -> bool:
        if not self._undo:
            return False
        cmd = self._undo.pop()
        for ch in reversed(cmd["changes"]):
            self._apply_change(ch, use_after=False)
        self._redo.append(cmd)
        self._set_dirty(True)
        self.undo_changed.emit()
        return True

    def redo(self) -> bool:
        if not self._redo:
            return False
        cmd = self._redo.pop()
        for ch in cmd["changes"]:
            self._apply_change(ch, use_after=True)
        self._undo.append(cmd)
        self._set_dirty(True)
        self.undo_changed.emit()
        return True

    def clear_history(self) -> None:
        self._undo.clear()
        self._redo.clear()
        self.undo_changed.emit()

    # ------------------------------------------------------------------ run status
    def set_run_status(self, status: RunStatus, message: str = "") -> None:
        self.run_status = status
        self.run_message = message
        self.run_status_changed.emit(status, message)

    # ------------------------------------------------------------------ journal replay / serialisation
    def apply_record(self, rec: dict) -> None:
        """Replay one journal record (not undoable, not re-recorded twice)."""
        op = rec.get("op")
        if op == "pose":
            T = rec.get("T")
            T = None if T is None else np.asarray(T, dtype=float).reshape(4, 4)
            sc = rec.get("score")
            self._write(rec["bone"], int(rec["index"]),
                        (T, int(rec.get("status", InstantStatus.EDITED)), float("nan") if sc is None else float(sc)))
        elif op == "flag":
            self._apply_flag(int(rec["index"]), bool(rec["on"]))
        elif op == "keyframe":
            self._apply_keyframe(int(rec["index"]), bool(rec["on"]))
        elif op == "display":
            self.view.cameras = {**self.view.cameras, str(rec["camera"]): dict(rec.get("settings", {}))}
            self.settings_changed.emit()
            return
        elif op == "current":
            self.set_current(int(rec["index"]))
            return
        else:
            return
        self._set_dirty(True)

    def to_dict(self) -> dict[str, Any]:
        """Readable, JSON-serialisable snapshot (see ``app/session.py``)."""
        bones = {}
        for b in self.bone_names:
            bones[b] = {
                "T_world_from_model_rowmajor": [None if not self.has_pose(b, i)
                                                else [float(x) for x in self.poses[b][i].reshape(16)]
                                                for i in range(self.n_instants)],
                "status": [InstantStatus(int(s)).name.lower() for s in self.status[b]],
                "score": [None if not np.isfinite(s) else float(s) for s in self.scores[b]],
            }
        return {
            "n_instants": self.n_instants,
            "current_index": self.current_index,
            "active_bone": self.active_bone,
            "nudge_camera": self.nudge_camera,
            "keyframes": sorted(int(k) for k in self.keyframes),
            "flagged": [int(i) for i in np.flatnonzero(self.flagged)],
            "steps": asdict(self.steps),
            "view": asdict(self.view),
            "bones": bones,
        }

    def load_dict(self, d: dict[str, Any]) -> None:
        """Restore a snapshot written by :meth:`to_dict` (clears undo history)."""
        if int(d.get("n_instants", self.n_instants)) != self.n_instants:
            raise InputError(f"session has {d.get('n_instants')} instants but the trial has {self.n_instants}")
        for b, bd in d.get("bones", {}).items():
            if b not in self.bone_names:
                raise InputError(f"session names bone {b!r}, which the trial does not have")
            Ts = bd.get("T_world_from_model_rowmajor", [])
            st = bd.get("status", [])
            sc = bd.get("score", [])
            for i in range(self.n_instants):
                T = Ts[i] if i < len(Ts) else None
                self.poses[b][i] = np.nan if T is None else np.asarray(T, float).reshape(4, 4)
                s = st[i] if i < len(st) else "untracked"
                self.status[b][i] = int(InstantStatus[s.upper()]) if isinstance(s, str) else int(s)
                v = sc[i] if i < len(sc) else None
                self.scores[b][i] = np.nan if v is None else float(v)
        self.keyframes = set(int(k) for k in d.get("keyframes", []))
        self.flagged[:] = False
        for i in d.get("flagged", []):
            self.flagged[int(i)] = True
        for k, v in d.get("steps", {}).items():
            if hasattr(self.steps, k):
                setattr(self.steps, k, float(v))
        for k, v in d.get("view", {}).items():
            if hasattr(self.view, k):
                setattr(self.view, k, v)
        if d.get("active_bone") in self.bone_names:
            self.active_bone = d["active_bone"]
        if d.get("nudge_camera") in self.camera_names:
            self.nudge_camera = d["nudge_camera"]
        self.clear_history()
        self.current_index = int(np.clip(d.get("current_index", 0), 0, max(self.n_instants - 1, 0)))
        for b in self.bone_names:
            self.poses_changed.emit(b, self.current_index)
        self.keyframes_changed.emit()
        self.status_changed.emit(-1)
        self.settings_changed.emit()
        self.active_changed.emit()
        self.current_changed.emit(self.current_index)

    # ------------------------------------------------------------------ copy / paste, interpolation, results
    def copy_poses(self, i: int | None = None) -> dict[str, np.ndarray]:
        """Copy every bone's displayed pose at instant ``i`` (default current) to :attr:`clipboard`."""
        i = self.current_index if i is None else int(i)
        self.clipboard = {b: self.display_pose(b, i) for b in self.bone_names}
        return {b: T.copy() for b, T in self.clipboard.items()}

    def paste_poses(self, i: int | None = None, bones=None) -> list[str]:
        """Set the copied poses at instant ``i`` (default current) as hand edits (one undo step);
        ``bones``: only these (default: every copied bone). Returns the bones pasted."""
        i = self.current_index if i is None else int(i)
        names = [b for b in (bones or self.bone_names) if b in self.clipboard]
        if not names:
            return []
        self.begin_group("paste pose")
        for b in names:
            self.set_pose(b, i, self.clipboard[b], status=InstantStatus.EDITED, label="paste pose")
        self.end_group()
        return names

    def interpolate_keyframes(self, bones=None, *, overwrite_automatic: bool = False) -> int:
        """Fill the instants between consecutive keyframes by interpolation (one undo step).

        For each bone, between two keyframes ``a < b`` (instants in :attr:`keyframes` where the bone
        has a pose), every instant without a pose (and, with ``overwrite_automatic``, every
        automatic one) gets the pose whose bone centre moves linearly in time and whose rotation is
        the spherical linear interpolation (SLERP) of the two keyframes' rotations, status
        ``INTERPOLATED``. Hand edits are never replaced. Returns the number of poses written.
        """
        from scipy.spatial.transform import Rotation, Slerp
        n = 0
        self.begin_group("interpolate")
        for b in (bones or self.bone_names):
            keys = sorted(k for k in self.keyframes if self.has_pose(b, k))
            c_model = self.centres_model_mm[b]
            for a, z in zip(keys[:-1], keys[1:]):
                Ta, Tz = self.poses[b][a], self.poses[b][z]
                ta, tz = float(self.times_s[a]), float(self.times_s[z])
                if tz <= ta:
                    continue
                slerp = Slerp([ta, tz], Rotation.from_matrix(np.stack([Ta[:3, :3], Tz[:3, :3]])))
                ca, cz = Ta[:3, :3] @ c_model + Ta[:3, 3], Tz[:3, :3] @ c_model + Tz[:3, 3]
                for i in range(a + 1, z):
                    st = int(self.status[b][i])
                    if self.has_pose(b, i) and not (overwrite_automatic and st in (InstantStatus.AUTOMATIC,
                                                                                    InstantStatus.INTERPOLATED)):
                        continue
                    if st == InstantStatus.EDITED:
                        continue
                    u = (float(self.times_s[i]) - ta) / (tz - ta)
                    R = slerp([float(self.times_s[i])]).as_matrix()[0]
                    c = (1.0 - u) * ca + u * cz
                    T = np.eye(4)
                    T[:3, :3] = R
                    T[:3, 3] = c - R @ c_model
                    self.set_pose(b, i, T, status=InstantStatus.INTERPOLATED, label="interpolate")
                    n += 1
        self.end_group()
        return n

    def set_result_poses(self, bone: str, poses: np.ndarray, scores: np.ndarray | None = None,
                         status: np.ndarray | None = None, keyframes=()) -> int:
        """Load tracking results (not undoable; used at trial load): every filled instant becomes
        ``AUTOMATIC`` with its score (or the given per-instant ``status``), not a keyframe; ``keyframes``
        are marked as such. Returns the number of poses loaded."""
        P = np.asarray(poses, float).reshape(-1, 4, 4)
        n = 0
        for i in range(min(len(P), self.n_instants)):
            if not np.all(np.isfinite(P[i])):
                continue
            self.poses[bone][i] = P[i]
            st = int(InstantStatus.AUTOMATIC)
            if status is not None and i < len(status) and np.isfinite(status[i]) and int(status[i]) in \
                    {int(x) for x in InstantStatus} and int(status[i]) != InstantStatus.FLAGGED:
                st = int(status[i])
            self.status[bone][i] = st
            if scores is not None and i < len(scores):
                self.scores[bone][i] = float(scores[i])
            n += 1
        for k in keyframes:
            if 0 <= int(k) < self.n_instants:
                self.keyframes.add(int(k))
        self.poses_changed.emit(bone, self.current_index)
        self.keyframes_changed.emit()
        self.status_changed.emit(-1)
        return n

    def poses_array(self, bone: str) -> np.ndarray:
        """(N, 4, 4) copy of a bone's stored poses (NaN where none)."""
        return self.poses[bone].copy()

    def set_initial_poses(self, bone: str, poses: np.ndarray, *, keyframes: bool = True) -> None:
        """Load an initial-guess (N, 4, 4) array: its filled instants become
        hand-set keyframes (not undoable; used at trial load)."""
        P = np.asarray(poses, float).reshape(-1, 4, 4)
        for i in range(min(len(P), self.n_instants)):
            if np.all(np.isfinite(P[i])):
                self.poses[bone][i] = P[i]
                self.status[bone][i] = int(InstantStatus.EDITED)
                if keyframes:
                    self.keyframes.add(i)
        self.poses_changed.emit(bone, self.current_index)
        self.keyframes_changed.emit()
        self.status_changed.emit(-1)
