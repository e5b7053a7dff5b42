"""GUI exports (Qt-free): .tra per bone, kinematics.csv / .mot and ligaments.csv
through the same core functions the CLI uses, and the overlay as PNG or MP4.

Every file is written atomically; existing files are replaced only with
``force`` / ``overwrite`` (the GUI asks first)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from core.io.timeline import format_timeline_csv
from core.io.kinematics_csv import read_kinematics_csv, write_mot
from core.io.tra import write_tra
from core.knee.export import export_kinematics_for_trial

__all__ = ["export_tra", "export_kinematics", "export_ligaments", "export_overlay_png", "export_overlay_mp4"]


def _check(out_dir: Path, names, force: bool) -> None:
    if force:
        return
    clash = [n for n in names if (out_dir / n).exists()]
    if clash:
        raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(clash)}")


def export_tra(state, resources, out_dir, *, force: bool = False) -> list[Path]:
    """``<bone>.tra`` for every bone (NaN lines where an instant has no pose), in each bone's
    pose-file frame (Autoscoper's volume frame for the TIFF bones of an Autoscoper cfg)."""
    out = Path(out_dir)
    names = [f"{b}.tra" for b in state.bone_names] + ["timeline.csv"]
    _check(out, names, force)
    files = []
    for b in state.bone_names:
        p = out / f"{b}.tra"
        P = state.poses_array(b)
        if state.trial is not None:
            P = state.trial.poses_to_tra(b, P)
        write_tra(p, P, overwrite=force)
        files.append(p)
    # timeline.csv as a tracking output folder has it, plus each bone's status and the keyframes, so that
    # opening this folder as --init (or File > Load results) gives these results back as results
    cols = {f"score_{b}": state.scores[b] for b in state.bone_names}
    cols.update({f"status_{b}": state.status[b].astype(float) for b in state.bone_names})
    cols["keyframe"] = np.array([1.0 if i in state.keyframes else 0.0 for i in range(state.n_instants)])
    digits = {k: 0 for k in cols if not k.startswith("score_")}
    p = out / "timeline.csv"
    atomic_write_text(p, format_timeline_csv(state.times_s, cols, digits=digits), overwrite=force)
    files.append(p)
    return files


def _need_knee(state):
    if not {"femur", "tibia"} <= set(state.bone_names):
        raise InputError("kinematics need a femur and a tibia in the trial")


def export_kinematics(state, resources, out_dir, *, force: bool = False, ligaments: bool = False) -> list[Path]:
    """kinematics.csv and kinematics.mot (and ligaments.csv when ``ligaments``)
    through ``core.knee.export.export_kinematics_for_trial``, the function the
    ``kneetrack kinematics`` / ``track`` commands call, so the files (and the knee
    model, :func:`core.knee.model.knee_model_for_trial`) are the same."""
    _need_knee(state)
    out = Path(out_dir)
    names = ["kinematics.csv", "kinematics.mot"] + (["ligaments.csv"] if ligaments else [])
    _check(out, names, force)
    poses = {b: state.poses_array(b) for b in ("femur", "tibia")}
    if not any(np.all(np.isfinite(poses["femur"][i])) and np.all(np.isfinite(poses["tibia"][i]))
               for i in range(state.n_instants)):
        raise InputError("no instant has both a femur and a tibia pose: nothing to export")
    acs = {b: resources.acs[b] for b in ("femur", "tibia") if b in resources.acs} or None
    written = export_kinematics_for_trial(state.trial, poses, out, force=force, ligaments=ligaments, acs=acs)
    kin = read_kinematics_csv(out / "kinematics.csv")
    mot = out / "kinematics.mot"
    write_mot(mot, kin.times_s, kin.values, side=state.side, name=Path(state.trial_path).parent.name, overwrite=force)
    return [Path(p) for p in written] + [mot]


def export_ligaments(state, resources, out_dir, *, force: bool = False) -> list[Path]:
    """ligaments.csv (+ kinematics.csv/.mot) — builds the knee model (seconds)."""
    return export_kinematics(state, resources, out_dir, force=force, ligaments=True)


def export_overlay_png(renderer, path, *, instant: int | None = None, overwrite: bool = False) -> Path:
    """The overlays of all cameras at one instant, side by side, as a PNG."""
    img = _mosaic(renderer, renderer.state.current_index if instant is None else instant, "raymarch")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes(), overwrite=overwrite)
    return Path(path)


def export_overlay_mp4(renderer, path, *, fps: float | None = None, overwrite: bool = False,
                       method: str = "splat", instants=None) -> Path:
    """All instants' overlays as an MP4 (mp4v) via cv2.VideoWriter (atomic)."""
    st = renderer.state
    idx = list(range(st.n_instants)) if instants is None else list(instants)
    if fps is None:
        fps = float(1.0 / np.median(np.diff(st.times_s))) if st.n_instants > 1 else 10.0
    first = _mosaic(renderer, idx[0], method)
    H, W = first.shape[:2]
    with atomic_path(path, suffix=".mp4", overwrite=overwrite) as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        if not vw.isOpened():
            raise InputError(f"{path}: cannot open an MP4 writer (OpenCV without a video encoder?)")
        try:
            for k, i in enumerate(idx):
                img = first if k == 0 else _mosaic(renderer, i, method)
                vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        finally:
            vw.release()
    return Path(path)


def _mosaic(renderer, i: int, method: str) -> np.ndarray:
    st = renderer.state
    tiles = []
    for cam in st.camera_names:
        t = renderer.render(cam, i, method=method)
        if t is None:
            c = st.cameras[cam]
            t = np.zeros((c.height_px, c.width_px, 3), np.uint8)
        tiles.append(t)
    H = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, H - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    img = np.concatenate(tiles, axis=1)
    label = f"instant {i}  t={st.times_s[i]:.3f} s"
    cv2.putText(img, label, (8, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.ascontiguousarray(img)
