"""Qt-free glue: open a trial into a :class:`app.state.SessionState` plus the
render resources (DRR bones, meshes, anatomical frames) the views need, and
build the trial's knee model (in a worker: see :mod:`app.logic.workspace`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import core.knee.anatomy as anatomy
import core.knee.model as km
from app.state import SessionState
from core.errors import InputError
from core.geometry.transforms import invert
from core.io.timeline import read_timeline_csv
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.knee.export import reference_pose_for
from core.render.drr import DrrBone
from core.runs.config import load_run_config

__all__ = ["Resources", "open_trial", "default_pose_for", "starting_poses", "knee_model_reason", "build_knee_model_for",
           "knee_model_job", "load_init_dir", "reference_pose"]


@dataclass
class Resources:
    """Per-trial render resources (built once at load)."""
    drr_bones: dict = field(default_factory=dict)     # bone -> core.render.drr.DrrBone
    meshes: dict = field(default_factory=dict)        # bone -> trimesh.Trimesh
    acs: dict = field(default_factory=dict)           # bone -> T_model_from_acs (4, 4)
    messages: list = field(default_factory=list)      # non-fatal problems (shown in the status bar)
    shared: dict = field(default_factory=dict)        # shared by every copy of a trial's resources

    @property
    def knee_model(self):
        """core.knee.model.KneeModel once built (in the background), else None."""
        return self.shared.get("knee_model")


def default_pose_for(cameras: list, centre_model_mm: np.ndarray) -> np.ndarray:
    """A pose placing the bone centre where the cameras' optical axes pass closest
    to each other (one camera: 60 % of the way from the source along its axis,
    a typical object position). Orientation = identity."""
    if not cameras:
        return np.eye(4)
    if len(cameras) == 1:
        # the point of the optical axis nearest the world origin (calibration
        # objects sit at the origin, near the imaged knee)
        cam = cameras[0]
        s, a = cam.source_world_mm, cam.optical_axis_world
        d = float(-s @ a)
        p = s + (d if d > 1.0 else 600.0) * a
    else:
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for cam in cameras:
            a = cam.optical_axis_world
            P = np.eye(3) - np.outer(a, a)
            A += P
            b += P @ cam.source_world_mm
        p = np.linalg.lstsq(A, b, rcond=None)[0]
    T = np.eye(4)
    T[:3, 3] = p - np.asarray(centre_model_mm, float)
    return T


def starting_poses(cameras: list, bone_names, centres_model_mm: dict, acs: dict | None = None) -> dict:
    """Poses shown for an untracked trial: every bone moved by ONE rigid transform, so the bones keep
    their relative pose in the CT (femur and tibia articulate, not on top of each other), with the
    middle of their centres where the cameras' optical axes meet (:func:`default_pose_for`) and,
    when the femur's or tibia's anatomical frame is known, its proximal axis along the first
    camera's image "up" and its anterior axis along the image's x (a lateral view's knee).

    Returns bone -> T_world_from_model (4, 4).
    """
    names = list(bone_names)
    if not names:
        return {}
    c_model = np.mean([np.asarray(centres_model_mm[b], float) for b in names], axis=0)
    R = np.eye(3)
    ref = next((acs[b] for b in ("femur", "tibia") if acs and b in acs), None)
    if ref is not None and cameras:
        cam = cameras[0]
        up_world, right_world = -cam.R[1], cam.R[0]           # image up (v decreases), image right
        A = np.asarray(ref, float)[:3, :3]                     # model <- acs: columns x anterior, y proximal, z right
        M_model = np.column_stack([A[:, 1], A[:, 0], np.cross(A[:, 1], A[:, 0])])
        M_world = np.column_stack([up_world, right_world, np.cross(up_world, right_world)])
        R = M_world @ M_model.T
    T = default_pose_for(cameras, np.zeros(3))
    T[:3, :3] = R
    T[:3, 3] = T[:3, 3] - R @ c_model
    return {b: T.copy() for b in names}


def open_trial(path, *, init_dir=None) -> tuple[SessionState, Resources]:
    """Load ``trial.toml`` -> (SessionState, Resources).

    ``init_dir``: optional folder of ``<bone>.tra`` initial guesses (their
    filled instants become keyframes). Raises InputError with a one-line message.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "trial.toml"
    trial = load_trial(p)
    tl = trial.timeline()
    key = _resource_key(trial)
    cached = _RES_CACHE.get(key)
    if cached is not None:
        res, centres = cached
        res = Resources(dict(res.drr_bones), dict(res.meshes), dict(res.acs), list(res.messages), res.shared)
        centres = dict(centres)
    else:
        res, centres = _build_resources(trial)
        _RES_CACHE.clear()  # keep one trial's resources (volumes can be large)
        _RES_CACHE[key] = (res, dict(centres))
    cams = {c.name: c.camera for c in trial.cameras}
    state = SessionState(trial.bone_names, trial.camera_names, tl.times_s, trial=trial,
                         centres_model_mm=centres, cameras=cams, camera_frames=tl.camera_frames,
                         side=trial.side, trial_path=str(Path(trial.path).resolve()))
    for b, T in starting_poses(list(cams.values()), trial.bone_names, centres, res.acs).items():
        state.set_default_pose(b, T)
    if init_dir is not None:
        load_init_dir(state, init_dir)
    state.dirty = False
    return state, res


_RES_CACHE: dict = {}


def _resource_key(trial) -> tuple:
    """Trial file + every bone file with its modification time and size, and how it is read
    (rescale, offset, flip, surface threshold: a sidecar or trial.toml may change them)."""
    parts = [str(Path(trial.path).resolve())]
    for b in trial.bones:
        parts.append((b.name, getattr(b, "rescale_slope", 1.0), getattr(b, "rescale_intercept", 0.0),
                      tuple(getattr(b, "offset_mm", ())), tuple(getattr(b, "flip", ())),
                      getattr(b, "mesh_threshold_hu", None), getattr(b, "autoscoper_frame", False)))
        for f in (b.volume_path, b.mesh_path, b.mask_path):
            if f is not None and Path(f).exists():
                st = Path(f).stat()
                parts.append((str(f), st.st_mtime_ns, st.st_size))
    return tuple(parts)


def _build_resources(trial) -> tuple[Resources, dict]:
    """DRR bones, meshes, ACS and nudge centres of a trial (the slow part of opening)."""
    res = Resources()
    centres = {}
    drr_options = load_run_config().tracking.drr_bone_options()   # the bone model runs use (one source)
    for b in trial.bone_names:
        vol = None
        try:
            vol = trial.load_volume(b)
        except InputError as exc:
            res.messages.append(str(exc))
        if vol is not None:
            try:
                db = DrrBone.from_volume(vol, name=b, **drr_options)
                res.drr_bones[b] = db
                centres[b] = np.asarray(db.centre_model_mm, float)
            except ValueError as exc:
                res.messages.append(f"{b}: {exc}")
        try:
            res.meshes[b] = trial.load_mesh(b)
        except InputError as exc:
            res.messages.append(str(exc))
        if b not in centres:
            if b in res.meshes:
                centres[b] = np.asarray(res.meshes[b].centroid, float)
            elif vol is not None:
                centres[b] = vol.centre_model_mm()
            else:
                centres[b] = np.zeros(3)
    for b, fn in (("femur", anatomy.femur_acs), ("tibia", anatomy.tibia_acs)):
        if b in res.meshes:
            try:
                res.acs[b] = np.asarray(fn(res.meshes[b], trial.side), float)
            except Exception as exc:  # noqa: BLE001 - ACS fitting is best-effort for display
                res.messages.append(f"{b} ACS: {exc}")
    return res, centres


def knee_model_reason(state: SessionState, res: Resources) -> str | None:
    """None if a knee model can be built for this trial, else why not."""
    if not {"femur", "tibia"} <= set(res.meshes) or not {"femur", "tibia"} <= set(res.acs):
        return "the knee model needs femur and tibia meshes with anatomical frames"
    return None


def reference_pose(res: Resources, side: str, poses: dict | None) -> np.ndarray:
    """Reference (CT) relative pose ``T_femur_from_tibia`` for strains, chosen as
    ``core.knee.export`` (and so ligaments.csv) chooses it; identity if unavailable."""
    if poses is None:
        return np.eye(4)
    Tf, Tt = np.asarray(poses["femur"], float), np.asarray(poses["tibia"], float)
    T_ft = np.array([invert(a) @ b if np.all(np.isfinite(a)) and np.all(np.isfinite(b)) else np.full((4, 4), np.nan)
                     for a, b in zip(Tf, Tt)])
    try:
        return np.asarray(reference_pose_for(T_ft, res.acs["femur"], res.acs["tibia"], side)[0], float)
    except Exception:  # noqa: BLE001 - no usable instant: fall back to the CT frame
        return np.eye(4)


def build_knee_model_for(trial, res: Resources, poses: dict | None = None):
    """The trial's knee model (slow: template transfer, seconds; run it in a worker).

    Built by :func:`core.knee.model.knee_model_for_trial`, the function the
    ligaments.csv export and MbMBT use (so a subject's own
    ``ligament_endpoints.csv`` beside trial.toml is honoured), with the CT
    (reference) relative pose chosen as the export chooses it
    (:func:`reference_pose`): the 3D strain colours and the exported strains agree.
    """
    T_femur_from_tibia_ct = reference_pose(res, trial.side, poses)
    return km.knee_model_for_trial(trial, T_femur_from_tibia_ct=T_femur_from_tibia_ct,
                                   acs={"femur": res.acs["femur"], "tibia": res.acs["tibia"]})


def knee_model_job(trial, res: Resources, poses: dict | None = None):
    """Generator for app.workers: yields the knee model once."""
    yield build_knee_model_for(trial, res, poses)


def load_init_dir(state: SessionState, init_dir) -> list[str]:
    """Load ``<bone>.tra`` files from a folder (each in its bone's pose-file frame,
    :func:`core.io.trial.read_trial_tra`); returns the bones loaded.

    A tracking output folder (a ``timeline.csv`` with ``score_<bone>`` columns, as ``kneetrack track``
    and the GUI's .tra export write it) is loaded as *results*: each filled instant keeps its score and
    its status (``status_<bone>`` column where there is one, else automatic), only the ``keyframe``
    column's instants are keyframes, and the confidence figures come with them (the timeline shows
    them, the suspects are found again). Otherwise the files are initial guesses: their filled instants
    become hand-set keyframes.
    """
    d = Path(init_dir)
    cols = {}
    tl = d / "timeline.csv"
    if tl.is_file():
        try:
            cols = read_timeline_csv(tl)[1]
        except InputError:
            cols = {}                  # not a kneetrack timeline.csv: the poses alone
    results = any(f"score_{b}" in cols for b in state.bone_names)
    loaded = []
    keys = np.flatnonzero(np.nan_to_num(cols.get("keyframe", np.zeros(0))) == 1.0) if results else ()
    for b in state.bone_names:
        f = d / f"{b}.tra"
        if f.is_file():
            P = read_tra(f, n_instants=state.n_instants)
            if state.trial is not None:
                P = state.trial.poses_from_tra(b, P)
            if results:
                state.set_result_poses(b, P, scores=cols.get(f"score_{b}"), status=cols.get(f"status_{b}"),
                                       keyframes=keys)
            else:
                state.set_initial_poses(b, P)
            loaded.append(b)
    if loaded:
        state.init_dir = str(d.resolve())
    if loaded and cols:
        state.load_confidence_columns(cols)
    return loaded
