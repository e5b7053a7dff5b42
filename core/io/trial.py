"""Trial folders (``kneetrack-trial/1``): read, validate and write ``trial.toml``.

See the trial format spec: paths in ``trial.toml`` are relative to its folder;
each camera has a MayaCam calibration, a frames folder or video, a frame rate
and the capture time of its frame 0; each bone a CT volume (HU), a mesh in the
volume's model frame (mm), optionally a mask and (TIFF only) a voxel size.

Extensions (optional keys; the README's format section documents them): per
camera ``frame_numbers = "order" | "names"`` (frame times from the numbers in
the file names); per bone ``rescale_slope`` / ``rescale_intercept``,
``offset_mm``, ``flip`` and ``autoscoper_frame`` (TIFF), ``mesh_threshold_hu``,
and ``mesh`` may be left out (the surface is then made from the volume).

:func:`load_trial` is the one place trials are read: a ``trial.toml`` (or its
folder), an Autoscoper ``.cfg`` (with its ``NAME.kneetrack.toml`` sidecar when
present, :mod:`core.io.autoscoper_cfg`), or such a sidecar itself. It checks
everything cheap (keys, types, files exist, calibrations parse, radiograph
sizes match the calibrations); volumes and meshes are loaded on demand and
cached. :func:`problems` lists non-fatal findings (for ``kneetrack info``).

Pose files: a bone's ``.tra`` files are in its model frame, or, with
``autoscoper_frame`` (every TIFF bone of a cfg), in Autoscoper's volume frame
(:mod:`core.io.tra`); :func:`read_trial_tra` / :func:`write_trial_tra` convert,
and every reader and writer of a trial's pose files goes through them.
"""
from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from core.geometry.camera import Camera
from core.errors import InputError
from core.io.atomic import atomic_write_text
from core.io.autoscoper_cfg import SIDECAR_SUFFIX, cfg_trial_source
from core.io.calibration import read_calibration
from core.io.meshes import DEFAULT_MESH_THRESHOLD_HU, mesh_from_volume, read_mesh
from core.io.radiographs import FrameSequence, open_frames
from core.io.timeline import Timeline, build_timeline
from core.io.toml_file import missing_file_message, read_toml, toml_value
from core.io.tra import T_model_from_autoscoper, apply_frame, read_tra, write_tra
from core.io.volumes import read_volume, tiff_shape

__all__ = ["FORMAT", "CameraSpec", "BoneSpec", "Trial", "load_trial", "write_trial_toml", "problems",
           "read_trial_tra", "write_trial_tra", "looks_like_hu", "SIDECAR_SUFFIX"]

FORMAT = "kneetrack-trial/1"
_TOP_KEYS = {"format", "name", "side", "cameras", "bones"}
_CAMERA_KEYS = {"name", "calibration", "frames", "frame_rate_hz", "first_frame_time_s", "frame_numbers"}
_CAMERA_REQUIRED = ("name", "calibration", "frames", "frame_rate_hz")
_BONE_KEYS = {"name", "volume", "mesh", "mask", "voxel_size_mm", "rescale_slope", "rescale_intercept",
              "offset_mm", "flip", "autoscoper_frame", "mesh_threshold_hu"}
_BONE_REQUIRED = ("name", "volume")
_FRAME_NUMBERS = ("order", "names")
_SIDES = ("right", "left")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


@dataclass
class CameraSpec:
    """One view of a trial.

    ``camera`` is the calibration read from ``calibration_path`` (named ``name``);
    frame n was captured at ``first_frame_time_s + n / frame_rate_hz`` (s), n the
    frame's position in the sequence, or with ``frame_numbers == "names"`` the
    number its file name carries (where every file has one).
    """

    name: str
    calibration_path: Path
    frames_path: Path
    frame_rate_hz: float
    first_frame_time_s: float
    camera: Camera
    frame_numbers: str = "order"


@dataclass
class BoneSpec:
    """One rigid body: its CT volume (HU), its mesh (model frame, mm), optional mask.

    Attributes
    ----------
    mesh_path : mesh file, or None: the surface is made from the volume
        (:func:`core.io.meshes.mesh_from_volume` at ``mesh_threshold_hu``; in memory,
        once per loaded trial).
    rescale_slope, rescale_intercept : HU = slope * stored value + intercept.
    offset_mm : (3,) added to the model frame of a TIFF volume (crops of one CT).
    flip : (3,) 0/1, a TIFF volume mirrored on load (Autoscoper's ``VolumeFlip``).
    autoscoper_frame : the bone's pose files (.tra) and its mesh file are in
        Autoscoper's volume frame (TIFF only); ``T_model_from_tra`` converts.
    T_model_from_tra : (4, 4) rigid, the pose files' frame -> model frame
        (identity unless ``autoscoper_frame``): ``T_world_from_model =
        T_world_from_tra @ inv(T_model_from_tra)``.
    """

    name: str
    volume_path: Path
    mesh_path: Path | None
    mask_path: Path | None = None
    voxel_size_mm: tuple | None = None
    rescale_slope: float = 1.0
    rescale_intercept: float = 0.0
    offset_mm: tuple = (0.0, 0.0, 0.0)
    flip: tuple = (0, 0, 0)
    autoscoper_frame: bool = False
    mesh_threshold_hu: float = DEFAULT_MESH_THRESHOLD_HU
    T_model_from_tra: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False, compare=False)


@dataclass
class Trial:
    """A loaded, validated trial folder.

    Attributes
    ----------
    path : the trial.toml file (or the Autoscoper cfg, or its sidecar, it was read from).
    root : folder holding it (paths in the file are relative to it).
    name, side : trial name and imaged knee ('right' | 'left').
    cameras, bones : specs in file order.
    autoscoper : the parsed cfg (core.io.autoscoper_cfg.AutoscoperConfig) when the
        trial came from one (its RenderResolution, OptimizationOffsets, version), else None.
    """

    path: Path
    root: Path
    name: str
    side: str
    cameras: list[CameraSpec]
    bones: list[BoneSpec]
    autoscoper: object | None = None
    _frames: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _volumes: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _meshes: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _timeline: Timeline | None = field(default=None, init=False, repr=False, compare=False)

    # --- lookup --------------------------------------------------------------
    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def bone_names(self) -> list[str]:
        return [b.name for b in self.bones]

    def camera_spec(self, name: str) -> CameraSpec:
        """The CameraSpec called ``name`` (KeyError listing the names otherwise)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"{self.path}: no camera {name!r} (cameras: {', '.join(self.camera_names)})")

    def camera(self, name: str) -> Camera:
        """Calibrated Camera of the view ``name``."""
        return self.camera_spec(name).camera

    def bone(self, name: str) -> BoneSpec:
        """The BoneSpec called ``name`` (KeyError listing the names otherwise)."""
        for b in self.bones:
            if b.name == name:
                return b
        raise KeyError(f"{self.path}: no bone {name!r} (bones: {', '.join(self.bone_names) or 'none'})")

    # --- data (lazy, cached) -------------------------------------------------
    def frames(self, camera_name: str) -> FrameSequence:
        """Lazy radiograph sequence of a camera (frames (H, W) float32 in [0, 1])."""
        spec = self.camera_spec(camera_name)
        if camera_name not in self._frames:
            self._frames[camera_name] = open_frames(spec.frames_path)
        return self._frames[camera_name]

    def frame_numbers(self, camera_name: str):
        """(n_frames,) frame numbers the camera's timeline uses (None: the frame order)."""
        spec = self.camera_spec(camera_name)
        if spec.frame_numbers != "names":
            return None
        return self.frames(camera_name).frame_numbers

    def timeline(self) -> Timeline:
        """Instants of the trial (sorted union of all cameras' frame times); cached."""
        if self._timeline is None:
            try:
                self._timeline = build_timeline(
                    [(c.name, len(self.frames(c.name)), c.frame_rate_hz, c.first_frame_time_s,
                      self.frame_numbers(c.name)) for c in self.cameras])
            except ValueError as exc:
                raise InputError(f"{self.path}: {exc}") from None
        return self._timeline

    def load_volume(self, bone_name: str):
        """The bone's CT volume (core.geometry.volume.Volume, HU after any rescale); cached."""
        b = self.bone(bone_name)
        if bone_name not in self._volumes:
            self._volumes[bone_name] = read_volume(
                b.volume_path, voxel_size_mm=b.voxel_size_mm, mask_path=b.mask_path,
                rescale_slope=b.rescale_slope, rescale_intercept=b.rescale_intercept,
                offset_mm=b.offset_mm if any(b.offset_mm) else None, flip=b.flip if any(b.flip) else None)
        return self._volumes[bone_name]

    def load_mesh(self, bone_name: str):
        """The bone's surface (trimesh.Trimesh, model frame mm); cached.

        A mesh file in Autoscoper's volume frame (``autoscoper_frame``) is moved into
        the model frame; without a mesh file the surface is made from the volume
        (marching cubes at ``mesh_threshold_hu``), kept in memory, never written.
        """
        b = self.bone(bone_name)
        if bone_name not in self._meshes:
            if b.mesh_path is None:
                mesh = mesh_from_volume(self.load_volume(bone_name), b.mesh_threshold_hu)
            else:
                mesh = read_mesh(b.mesh_path)
                if b.autoscoper_frame:
                    mesh.apply_transform(np.asarray(b.T_model_from_tra, float))
            self._meshes[bone_name] = mesh
        return self._meshes[bone_name]

    # --- pose files ------------------------------------------------------------
    def poses_from_tra(self, bone_name: str, poses: np.ndarray) -> np.ndarray:
        """Poses as a pose file of the bone holds them -> ``T_world_from_model`` (same shape, NaN kept)."""
        T = self.bone(bone_name).T_model_from_tra
        return apply_frame(poses, np.linalg.inv(T))

    def poses_to_tra(self, bone_name: str, poses: np.ndarray) -> np.ndarray:
        """``T_world_from_model`` -> the poses the bone's pose files hold (same shape, NaN kept)."""
        return apply_frame(poses, self.bone(bone_name).T_model_from_tra)


# --- reading -----------------------------------------------------------------

def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _str(d: dict, key: str, where: str, p: Path) -> str:
    v = d[key]
    if not isinstance(v, str) or not v.strip():
        raise InputError(f"{p}: {where}: '{key}' must be a non-empty string, got {v!r}")
    return v


def _resolve(root: Path, rel: str) -> Path:
    q = Path(rel)
    return q if q.is_absolute() else root / q


def _check_keys(d, allowed: set, required, where: str, p: Path) -> None:
    if not isinstance(d, dict):
        raise InputError(f"{p}: {where} must be a table, got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            raise InputError(f"{p}: {where}: unknown key '{k}' (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in d:
            raise InputError(f"{p}: {where}: missing key '{k}'")


def _name(d: dict, where: str, p: Path, seen: set, what: str) -> str:
    nm = _str(d, "name", where, p)
    if not _NAME_RE.match(nm):
        raise InputError(f"{p}: {where}: {what} name {nm!r} must be letters, digits, '_', '-', '.' "
                         f"(it is used in file names)")
    if nm in seen:
        raise InputError(f"{p}: duplicate {what} name {nm!r}")
    seen.add(nm)
    return nm


def _read_camera(d: dict, i: int, root: Path, p: Path, seen: set) -> tuple[CameraSpec, FrameSequence]:
    where = f"cameras[{i}]"
    _check_keys(d, _CAMERA_KEYS, _CAMERA_REQUIRED, where, p)
    name = _name(d, where, p, seen, "camera")
    where = f"camera {name!r}"
    rate = d["frame_rate_hz"]
    if not _is_number(rate) or not math.isfinite(rate) or rate <= 0:
        raise InputError(f"{p}: {where}: frame_rate_hz must be a finite number > 0, got {rate!r}")
    t0 = d.get("first_frame_time_s", 0.0)
    if not _is_number(t0) or not math.isfinite(t0):
        raise InputError(f"{p}: {where}: first_frame_time_s must be a finite number, got {t0!r}")
    cal = _resolve(root, _str(d, "calibration", where, p))
    if not cal.is_file():
        raise InputError(f"{_missing(cal, 'calibration file')} (camera {name!r} in {p})")
    cam = read_calibration(cal, name)
    fr = _resolve(root, _str(d, "frames", where, p))
    if not fr.exists():
        raise InputError(f"{_missing(fr, 'radiograph folder or video')} (camera {name!r} in {p})")
    fn = d.get("frame_numbers", "order")
    if fn not in _FRAME_NUMBERS:
        raise InputError(f"{p}: {where}: frame_numbers must be 'order' or 'names', got {fn!r}")
    seq = open_frames(fr)
    seq.check_sizes()
    H, W = seq.shape_hw
    if (W, H) != (cam.width_px, cam.height_px):
        first = seq.files[0] if seq.files else fr
        raise InputError(f"{first}: radiograph size {W}x{H} differs from the calibration's image size "
                         f"{cam.width_px}x{cam.height_px} ({cal.name}, camera {name!r})")
    spec = CameraSpec(name=name, calibration_path=cal, frames_path=fr, frame_rate_hz=float(rate),
                      first_frame_time_s=float(t0), camera=cam, frame_numbers=fn)
    return spec, seq


def _read_bone(d: dict, i: int, root: Path, p: Path, seen: set) -> BoneSpec:
    where = f"bones[{i}]"
    _check_keys(d, _BONE_KEYS, _BONE_REQUIRED, where, p)
    name = _name(d, where, p, seen, "bone")
    where = f"bone {name!r}"
    vol = _resolve(root, _str(d, "volume", where, p))
    if not vol.exists():
        raise InputError(f"{_missing(vol, 'volume file')} (bone {name!r} in {p})")
    mesh = None
    if "mesh" in d:
        mesh = _resolve(root, _str(d, "mesh", where, p))
        if not mesh.is_file():
            raise InputError(f"{_missing(mesh, 'mesh file')} (bone {name!r} in {p})")
    mask = None
    if "mask" in d:
        mask = _resolve(root, _str(d, "mask", where, p))
        if not mask.exists():
            raise InputError(f"{_missing(mask, 'mask file')} (bone {name!r} in {p})")
    vs = None
    if "voxel_size_mm" in d:
        v = d["voxel_size_mm"]
        if (not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v)
                or not all(math.isfinite(x) and x > 0 for x in v)):
            raise InputError(f"{p}: {where}: voxel_size_mm must be 3 positive numbers, got {v!r}")
        vs = tuple(float(x) for x in v)
    is_tiff = vol.suffix.lower() in (".tif", ".tiff")
    if is_tiff and vs is None:
        raise InputError(f"{p}: {where}: TIFF volume {vol.name} needs voxel_size_mm = [sx, sy, sz]")
    extra = {}
    for k in ("rescale_slope", "rescale_intercept", "mesh_threshold_hu"):
        if k in d:
            v = d[k]
            if not _is_number(v) or not math.isfinite(v) or (k == "rescale_slope" and v == 0):
                other = " other than 0" if k == "rescale_slope" else ""
                raise InputError(f"{p}: {where}: {k} must be a finite number{other}, got {v!r}")
            extra[k] = float(v)
    if "offset_mm" in d:
        v = d["offset_mm"]
        if (not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) and math.isfinite(x) for x in v)):
            raise InputError(f"{p}: {where}: offset_mm must be 3 finite numbers, got {v!r}")
        extra["offset_mm"] = tuple(float(x) for x in v)
    if "flip" in d:
        v = d["flip"]
        if (not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) and x in (0, 1) for x in v)):
            raise InputError(f"{p}: {where}: flip must be 3 values 0 or 1, got {v!r}")
        extra["flip"] = tuple(int(x) for x in v)
    if "autoscoper_frame" in d:
        v = d["autoscoper_frame"]
        if not isinstance(v, bool):
            raise InputError(f"{p}: {where}: autoscoper_frame must be true or false, got {v!r}")
        extra["autoscoper_frame"] = v
    for k in ("offset_mm", "flip", "autoscoper_frame"):
        if k in extra and not is_tiff and any(np.atleast_1d(extra[k])):
            raise InputError(f"{p}: {where}: {k} is for TIFF volumes only ({vol.name} carries its own frame)")
    spec = BoneSpec(name=name, volume_path=vol, mesh_path=mesh, mask_path=mask, voxel_size_mm=vs, **extra)
    if spec.autoscoper_frame:
        spec.T_model_from_tra = T_model_from_autoscoper(tiff_shape(vol), vs, spec.flip, spec.offset_mm)
    return spec


def _missing(p: Path, what: str) -> str:
    """Why ``p`` is not a readable file: a folder, a broken link, a link loop, or absent."""
    return missing_file_message(p, what)


def is_cfg_path(path) -> bool:
    """True for an Autoscoper ``.cfg`` or a ``NAME.kneetrack.toml`` sidecar (see :func:`load_trial`)."""
    n = Path(path).name.lower()
    return n.endswith(".cfg") or n.endswith(SIDECAR_SUFFIX)


def load_trial(path, *, cfg_options: dict | None = None) -> Trial:
    """Read and validate a trial: the one place trials are loaded.

    Parameters
    ----------
    path : ``trial.toml`` or the folder holding it; or an Autoscoper ``.cfg``
        (its ``NAME.kneetrack.toml`` sidecar next to it is read when present);
        or a ``*.kneetrack.toml`` sidecar (anywhere; its ``cfg`` key names the cfg).
    cfg_options : for a cfg or sidecar only: options over the sidecar's
        (:func:`core.io.autoscoper_cfg.read_cfg_options` keys, e.g. ``side``,
        ``frame_rate_hz``, ``femur``, ``tibia``).

    Raises
    ------
    InputError
        One line naming the file and the problem: missing file, invalid TOML,
        wrong format string, unknown or missing key, bad name/side/frame rate,
        duplicate camera or bone names, unreadable calibration or frames,
        radiograph size different from the calibration's image size; for a
        cfg, its own errors (:func:`core.io.autoscoper_cfg.read_autoscoper_cfg`).
    """
    p = Path(path)
    if is_cfg_path(p) and not p.is_dir():
        p_abs, root, doc, cfg = cfg_trial_source(p, cfg_options)
        trial = _trial_from_doc(doc, root, p_abs)
        trial.autoscoper = cfg
        return trial
    if cfg_options:
        raise InputError(f"{p}: Autoscoper cfg options ({', '.join(sorted(cfg_options))}) apply to a .cfg "
                         f"trial only, not to a trial.toml")
    if p.is_dir() and p.suffix.lower() == ".toml":
        raise InputError(f"{p}: is a folder, not a trial file")
    if p.is_dir():
        p = p / "trial.toml"
    if not p.is_file():
        raise InputError(_missing(p, "trial file"))
    try:
        p = p.resolve()
    except (OSError, RuntimeError):
        raise InputError(f"{p}: symbolic link loop") from None
    root = p.parent
    doc = read_toml(p, "trial file")                # a UTF-8 BOM is harmless, as elsewhere
    return _trial_from_doc(doc, root, p)


def _trial_from_doc(doc: dict, root: Path, p: Path) -> Trial:
    """Validate a trial.toml document (paths relative to ``root``; ``p`` names it in messages)."""
    _check_keys(doc, _TOP_KEYS, ("format", "name", "side", "cameras"), "trial", p)
    if doc["format"] != FORMAT:
        raise InputError(f"{p}: format must be {FORMAT!r}, got {doc['format']!r}")
    name = _str(doc, "name", "trial", p)
    side = doc["side"]
    if side not in _SIDES:
        raise InputError(f"{p}: side must be 'right' or 'left', got {side!r}")
    cams = doc["cameras"]
    if not isinstance(cams, list) or not cams:
        raise InputError(f"{p}: at least one [[cameras]] entry is needed")
    bones = doc.get("bones", [])
    if not isinstance(bones, list):
        raise InputError(f"{p}: 'bones' must be an array of tables ([[bones]])")
    seen_c: set = set()
    seen_b: set = set()
    cam_specs, seqs = [], {}
    for i, d in enumerate(cams):
        spec, seq = _read_camera(d, i, root, p, seen_c)
        cam_specs.append(spec)
        seqs[spec.name] = seq
    bone_specs = [_read_bone(d, i, root, p, seen_b) for i, d in enumerate(bones)]
    trial = Trial(path=p, root=root, name=name, side=side, cameras=cam_specs, bones=bone_specs)
    trial._frames.update(seqs)
    return trial


# --- writing -----------------------------------------------------------------

_toml_value = toml_value      # one TOML writer (core.io.toml_file)


def _rel(root: Path, v) -> str:
    """Path-like -> posix string relative to ``root`` when absolute."""
    q = Path(v)
    if q.is_absolute():
        try:
            q = Path(os.path.relpath(q, root))
        except ValueError:  # other drive (Windows)
            pass
    return q.as_posix()


_FLOAT_KEYS = {"frame_rate_hz", "first_frame_time_s", "rescale_slope", "rescale_intercept", "mesh_threshold_hu"}
_PATH_KEYS = {"calibration", "frames", "volume", "mesh", "mask"}
_CAM_ORDER = ["name", "calibration", "frames", "frame_rate_hz", "first_frame_time_s", "frame_numbers"]
_BONE_ORDER = ["name", "volume", "mesh", "mask", "voxel_size_mm", "rescale_slope", "rescale_intercept",
               "offset_mm", "flip", "autoscoper_frame", "mesh_threshold_hu"]


def _table(kind: str, d: dict, allowed: set, required, order: list, root: Path) -> list[str]:
    for k in d:
        if k not in allowed:
            raise ValueError(f"[[{kind}]]: unknown key {k!r} (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in d:
            raise ValueError(f"[[{kind}]]: missing key {k!r}")
    lines = [f"[[{kind}]]"]
    for k in order:
        if k not in d or d[k] is None:
            continue
        v = d[k]
        if k in _PATH_KEYS:
            v = _rel(root, v)
        elif k in _FLOAT_KEYS:
            v = float(v)
        elif k in ("voxel_size_mm", "offset_mm"):
            v = [float(x) for x in v]
        elif k == "flip":
            v = [int(x) for x in v]
        elif k == "autoscoper_frame":
            v = bool(v)
        lines.append(f"{k} = {_toml_value(v)}")
    return lines


def write_trial_toml(path, name: str, side: str, cameras: list[dict], bones: list[dict], *,
                     overwrite: bool = False) -> Path:
    """Write ``trial.toml`` in the spec's layout (atomic); returns its path.

    Parameters
    ----------
    path : the .toml file, or a folder (then ``folder/trial.toml``).
    name, side : trial name; 'right' | 'left'.
    cameras : dicts with keys name, calibration, frames, frame_rate_hz
        [, first_frame_time_s]; paths absolute or relative to the trial folder
        (absolute ones are written relative to it).
    bones : dicts with keys name, volume [, mesh, mask, voxel_size_mm, rescale_slope,
        rescale_intercept, offset_mm, flip, autoscoper_frame, mesh_threshold_hu].
    overwrite : replace an existing file.

    Raises ValueError on unknown/missing keys or a bad side; OutputExistsError
    if the file exists and not ``overwrite``. Does not check that files exist
    (``load_trial`` does).
    """
    p = Path(path)
    if p.is_dir() or p.suffix.lower() != ".toml":
        p = p / "trial.toml"
    root = p.parent.resolve() if p.parent.exists() else Path(os.path.abspath(p.parent))
    if side not in _SIDES:
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    lines = [f"format = {_toml_value(FORMAT)}", f"name = {_toml_value(str(name))}",
             f"side = {_toml_value(side)}"]
    for d in cameras:
        lines += [""] + _table("cameras", d, _CAMERA_KEYS, _CAMERA_REQUIRED, _CAM_ORDER, root)
    for d in bones:
        lines += [""] + _table("bones", d, _BONE_KEYS, _BONE_REQUIRED, _BONE_ORDER, root)
    text = "\n".join(lines) + "\n"
    tomllib.loads(text)  # self-check: what we write must parse
    atomic_write_text(p, text, overwrite=overwrite)
    return p


# --- non-fatal findings ----------------------------------------------------------

def looks_like_hu(vmin: float, vmax: float) -> bool:
    """False for value ranges no CT in HU has: nothing below 0 (air is -1000 HU) and the
    maximum of an unsigned 12/16-bit stack (< 5000), e.g. 0..4095; or no value >= 300."""
    if not vmax >= 300:
        return False
    return not (vmin >= 0 and vmax < 5000)


def problems(trial: Trial) -> list[str]:
    """Non-fatal findings about a loaded trial, one line each (empty = none).

    Checks: cameras with different frame counts; frame numbers asked for but
    unusable; a multi-camera timeline that is neither synchronous nor interleaved;
    volume without bone-like HU (max < 300) or whose values do not look like HU
    (:func:`looks_like_hu`: min >= 0 and max < 5000, a raw 12-bit stack);
    mask with no voxel set; no surface could be made from the volume; mesh not
    inside its volume's bounds (beyond one voxel); mesh not watertight. Loads
    volumes and meshes (cached on the trial).
    """
    out: list[str] = []
    counts = {c.name: len(trial.frames(c.name)) for c in trial.cameras}
    if len(set(counts.values())) > 1:
        out.append("cameras have different frame counts: "
                   + ", ".join(f"{k} {v}" for k, v in counts.items()))
    for c in trial.cameras:
        if c.frame_numbers == "names" and trial.frames(c.name).frame_numbers is None:
            why = trial.frames(c.name).frame_numbers_problem or "the frames carry no frame numbers"
            out.append(f"camera {c.name}: {why}; its frames are timed by their order instead")
    if len(trial.cameras) > 1:
        tl = trial.timeline()
        if not tl.is_synchronous and not tl.is_interleaved:
            n_multi = int(np.sum(tl.n_cameras_per_instant > 1))
            out.append(f"timeline is neither synchronous nor interleaved: {n_multi} of {tl.n_instants} "
                       f"instants imaged by several cameras")
    for b in trial.bones:
        vol = trial.load_volume(b.name)
        vmax = float(vol.voxels_hu.max()) if vol.voxels_hu.size else float("nan")
        vmin = float(vol.voxels_hu.min()) if vol.voxels_hu.size else float("nan")
        if not vmax >= 300:
            out.append(f"bone {b.name}: volume {b.volume_path.name} max value {vmax:.0f} < 300: "
                       f"no bone-like HU (is it in Hounsfield units?)")
        elif not looks_like_hu(vmin, vmax):
            out.append(f"bone {b.name}: volume {b.volume_path.name} values {vmin:.0f}..{vmax:.0f} do not look like "
                       f"HU (none below 0: raw scanner values?); give rescale_slope / rescale_intercept "
                       f"(for a cfg: --rescale or its sidecar)")
        if vol.mask is not None and not vol.mask.any():
            out.append(f"bone {b.name}: mask {b.mask_path.name} has no voxel set")
        try:
            mesh = trial.load_mesh(b.name)
        except InputError as exc:
            if b.mesh_path is not None:
                raise
            out.append(f"bone {b.name}: {exc}")
            continue
        ijk = vol.model_to_voxel(np.asarray(mesh.vertices, float))
        lo, hi = -1.0, np.array(vol.shape, float)  # one voxel of slack each side
        outside = np.any((ijk < lo) | (ijk > hi), axis=1)
        if outside.any():
            out.append(f"bone {b.name}: {int(outside.sum())} of {len(ijk)} mesh vertices lie outside the "
                       f"volume {b.volume_path.name} (mesh and volume in different frames?)")
        if not mesh.is_watertight:
            what = b.mesh_path.name if b.mesh_path is not None else "made from the volume"
            out.append(f"bone {b.name}: mesh ({what}) is not watertight")
    return out


def _frame_name(seq, i: int) -> str:
    files = getattr(seq, "files", None) or getattr(seq, "paths", None)
    try:
        return str(files[i])
    except (TypeError, IndexError, KeyError):
        return str(getattr(seq, "path", "radiographs"))


def check_for_run(trial: Trial, bones: Sequence[str] | None = None, *, frames: str = "ends",
                  init: dict | None = None, init_dir=None) -> None:
    """What a tracking run needs, checked before any work; InputError (one line) naming the file.

    For each bone (default: all): the volume loads and holds bone-like values
    (some voxel of 300 HU or more), the mesh loads (or can be made) and lies
    inside its volume's box (at most 10 % of its vertices more than 5 mm
    outside: a mesh in another frame, or another bone's mesh, gives
    kinematics that mean nothing). For each camera, ``frames``: 'ends' the
    first and last frames, 'all' every frame (:meth:`FrameSequence.check_frames`),
    read as finite images with some contrast (not blank). With ``init``
    (bone -> (N, 4, 4) initial guesses, ``INIT_DIR/<bone>.tra``): every pose
    given projects the bone into the image of each camera that saw its instant
    (:func:`check_init_in_view`).
    """
    if frames not in ("ends", "all"):
        raise ValueError(f"frames must be 'ends' or 'all', not {frames!r}")
    names = list(bones) if bones else trial.bone_names
    for c in trial.cameras:
        seq = trial.frames(c.name)
        if frames == "all":
            try:
                seq.check_frames()
            except InputError as exc:
                raise InputError(f"{exc} (camera {c.name})") from None
            continue
        for i in sorted({0, len(seq) - 1}):
            img = seq[i]                 # raises InputError naming the frame file when unreadable
            if float(img.max()) == float(img.min()):
                raise InputError(f"{_frame_name(seq, i)}: blank radiograph (every pixel {float(img.min()):g}) "
                                 f"in camera {c.name}, frame {i}")
    for name in names:
        b = trial.bone(name)
        vol = trial.load_volume(name)
        vmax = float(vol.voxels_hu.max())
        if not vmax >= 300:
            raise InputError(f"{b.volume_path}: no bone-like values (maximum {vmax:.0f} < 300 HU): not a bone CT "
                             f"in HU (give rescale_slope / rescale_intercept)")
        mesh = trial.load_mesh(name)
        pts = np.asarray(mesh.vertices, float)
        ijk = vol.model_to_voxel(pts)
        sp = np.linalg.norm(np.asarray(vol.T_model_from_voxel, float)[:3, :3], axis=0)
        pad = 5.0 / sp                                   # 5 mm in voxels, per axis
        outside = np.any((ijk < -0.5 - pad) | (ijk > np.array(vol.shape, float) - 0.5 + pad), axis=1)
        if outside.mean() > 0.10:
            what = b.mesh_path if b.mesh_path is not None else f"bone {name}'s mesh"
            centre_mm = vol.T_model_from_voxel[:3, :3] @ ((np.array(vol.shape, float) - 1) / 2) \
                + vol.T_model_from_voxel[:3, 3]
            dist = float(np.linalg.norm(pts.mean(axis=0) - centre_mm))
            raise InputError(f"{what}: {100 * outside.mean():.0f} % of the mesh lies outside its volume "
                             f"{b.volume_path.name} (centres {dist:.0f} mm apart): another bone's mesh, or a "
                             f"mesh in another frame")
    if init is not None:
        check_init_in_view(trial, {b: init[b] for b in names if b in init}, init_dir)


def _bone_box_model_mm(trial: Trial, name: str) -> np.ndarray:
    """(8, 3) corners of the bone's mesh bounding box, model frame, mm."""
    pts = np.asarray(trial.load_mesh(name).vertices, float)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def check_init_in_view(trial: Trial, init: dict, init_dir=None) -> None:
    """Every initial pose projects its bone into the image of each camera that saw that instant.

    ``init``: bone -> (N, 4, 4) ``T_world_from_model`` (NaN lines = none), as read from
    ``INIT_DIR/<bone>.tra``. The bone's box (its mesh's bounding box) at each given pose is
    projected through each camera of the instant: it must lie in front of the X-ray source
    and overlap the image. Raises InputError naming the init file, the line, the bone, the
    instant and the camera (a pose in another frame or unit, another bone's pose, a
    keyframe typed on the wrong line) before any work.
    """
    tl = trial.timeline()
    for b, P in init.items():
        P = np.asarray(P, float).reshape(-1, 4, 4)
        where = Path(init_dir) / f"{b}.tra" if init_dir is not None else f"initial guess of {b}"
        corners = np.c_[_bone_box_model_mm(trial, b), np.ones(8)]
        given = np.flatnonzero(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1))
        for i in given[given < tl.n_instants]:
            pts_world = (corners @ P[i].T)[:, :3]
            for cname in tl.cameras_at(int(i)):
                cam = trial.camera(cname)
                z = cam.to_cam(pts_world)[:, 2]
                if np.any(z <= 0):
                    raise InputError(f"{where}: line {i + 1} (instant {i}): bone {b} is "
                                     f"{'behind' if np.all(z <= 0) else 'around'} camera {cname}'s X-ray source "
                                     f"at this pose (not between source and image)")
                uv = cam.project(pts_world)
                (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
                if u1 < 0 or v1 < 0 or u0 > cam.width_px or v0 > cam.height_px:
                    raise InputError(f"{where}: line {i + 1} (instant {i}): bone {b} projects outside camera "
                                     f"{cname}'s {cam.width_px}x{cam.height_px} px image at this pose (its box "
                                     f"spans u {u0:.0f}..{u1:.0f}, v {v0:.0f}..{v1:.0f} px)")


# --- pose files of a trial's bones ------------------------------------------------

def read_trial_tra(trial: Trial, bone_name: str, path, *, n_instants: int | None = None,
                   column_major: bool = False, exact: bool = False) -> np.ndarray:
    """A pose file of ``bone_name`` -> (N, 4, 4) ``T_world_from_model`` (NaN = no pose).

    :func:`core.io.tra.read_tra`, then the bone's pose-file frame converted into
    its model frame (Autoscoper's volume frame for ``autoscoper_frame`` bones).
    """
    return trial.poses_from_tra(bone_name, read_tra(path, n_instants=n_instants, column_major=column_major,
                                                   exact=exact))


def write_trial_tra(trial: Trial, bone_name: str, path, poses: np.ndarray, *, overwrite: bool = False) -> None:
    """(N, 4, 4) ``T_world_from_model`` of ``bone_name`` -> its pose file (in the bone's pose-file frame)."""
    write_tra(path, trial.poses_to_tra(bone_name, poses), overwrite=overwrite)
