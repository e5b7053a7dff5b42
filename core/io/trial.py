"""Trial folders (``kneetrack-trial/1``): read, validate and write ``trial.toml``.

See the trial format spec: paths in ``trial.toml`` are relative to its folder;
each camera has a MayaCam calibration, a frames folder or video, a frame rate
and the capture time of its frame 0; each bone a CT volume (HU), a mesh in the
volume's model frame (mm), optionally a mask and (TIFF only) a voxel size.

:func:`load_trial` checks everything cheap (keys, types, files exist,
calibrations parse, radiograph sizes match the calibrations); volumes and
meshes are loaded on demand and cached. :func:`problems` lists non-fatal
findings (for ``kneetrack info``).
"""
from __future__ import annotations

import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.geometry.camera import Camera
from core.errors import InputError
from core.io.atomic import atomic_write_text
from core.io.calibration import read_calibration
from core.io.meshes import read_mesh
from core.io.radiographs import FrameSequence, open_frames
from core.io.timeline import Timeline, build_timeline
from core.io.volumes import read_volume

__all__ = ["FORMAT", "CameraSpec", "BoneSpec", "Trial", "load_trial", "write_trial_toml", "problems"]

FORMAT = "kneetrack-trial/1"
_TOP_KEYS = {"format", "name", "side", "cameras", "bones"}
_CAMERA_KEYS = {"name", "calibration", "frames", "frame_rate_hz", "first_frame_time_s"}
_CAMERA_REQUIRED = ("name", "calibration", "frames", "frame_rate_hz")
_BONE_KEYS = {"name", "volume", "mesh", "mask", "voxel_size_mm"}
_BONE_REQUIRED = ("name", "volume", "mesh")
_SIDES = ("right", "left")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


@dataclass
class CameraSpec:
    """One view of a trial.

    ``camera`` is the calibration read from ``calibration_path`` (named ``name``);
    frame n was captured at ``first_frame_time_s + n / frame_rate_hz`` (s).
    """

    name: str
    calibration_path: Path
    frames_path: Path
    frame_rate_hz: float
    first_frame_time_s: float
    camera: Camera


@dataclass
class BoneSpec:
    """One rigid body: its CT volume (HU), its mesh (model frame, mm), optional mask."""

    name: str
    volume_path: Path
    mesh_path: Path
    mask_path: Path | None = None
    voxel_size_mm: tuple | None = None


@dataclass
class Trial:
    """A loaded, validated trial folder.

    Attributes
    ----------
    path : the trial.toml file.
    root : folder holding it (paths in the file are relative to it).
    name, side : trial name and imaged knee ('right' | 'left').
    cameras, bones : specs in file order.
    """

    path: Path
    root: Path
    name: str
    side: str
    cameras: list[CameraSpec]
    bones: list[BoneSpec]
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

    def timeline(self) -> Timeline:
        """Instants of the trial (sorted union of all cameras' frame times); cached."""
        if self._timeline is None:
            try:
                self._timeline = build_timeline(
                    [(c.name, len(self.frames(c.name)), c.frame_rate_hz, c.first_frame_time_s)
                     for c in self.cameras])
            except ValueError as exc:
                raise InputError(f"{self.path}: {exc}") from None
        return self._timeline

    def load_volume(self, bone_name: str):
        """The bone's CT volume (core.geometry.volume.Volume, HU); cached."""
        b = self.bone(bone_name)
        if bone_name not in self._volumes:
            self._volumes[bone_name] = read_volume(b.volume_path, voxel_size_mm=b.voxel_size_mm,
                                                   mask_path=b.mask_path)
        return self._volumes[bone_name]

    def load_mesh(self, bone_name: str):
        """The bone's surface (trimesh.Trimesh, model frame mm); cached."""
        b = self.bone(bone_name)
        if bone_name not in self._meshes:
            self._meshes[bone_name] = read_mesh(b.mesh_path)
        return self._meshes[bone_name]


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
        raise InputError(f"{cal}: calibration file not found (camera {name!r} in {p})")
    cam = read_calibration(cal, name)
    fr = _resolve(root, _str(d, "frames", where, p))
    if not fr.exists():
        raise InputError(f"{fr}: radiograph folder or video not found (camera {name!r} in {p})")
    seq = open_frames(fr)
    seq.check_sizes()
    H, W = seq.shape_hw
    if (W, H) != (cam.width_px, cam.height_px):
        first = seq.files[0] if seq.files else fr
        raise InputError(f"{first}: radiograph size {W}x{H} differs from the calibration's image size "
                         f"{cam.width_px}x{cam.height_px} ({cal.name}, camera {name!r})")
    spec = CameraSpec(name=name, calibration_path=cal, frames_path=fr, frame_rate_hz=float(rate),
                      first_frame_time_s=float(t0), camera=cam)
    return spec, seq


def _read_bone(d: dict, i: int, root: Path, p: Path, seen: set) -> BoneSpec:
    where = f"bones[{i}]"
    _check_keys(d, _BONE_KEYS, _BONE_REQUIRED, where, p)
    name = _name(d, where, p, seen, "bone")
    where = f"bone {name!r}"
    vol = _resolve(root, _str(d, "volume", where, p))
    if not vol.exists():
        raise InputError(f"{vol}: volume file not found (bone {name!r} in {p})")
    mesh = _resolve(root, _str(d, "mesh", where, p))
    if not mesh.is_file():
        raise InputError(f"{mesh}: mesh file not found (bone {name!r} in {p})")
    mask = None
    if "mask" in d:
        mask = _resolve(root, _str(d, "mask", where, p))
        if not mask.exists():
            raise InputError(f"{mask}: mask file not found (bone {name!r} in {p})")
    vs = None
    if "voxel_size_mm" in d:
        v = d["voxel_size_mm"]
        if (not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v)
                or not all(math.isfinite(x) and x > 0 for x in v)):
            raise InputError(f"{p}: {where}: voxel_size_mm must be 3 positive numbers, got {v!r}")
        vs = tuple(float(x) for x in v)
    if vol.suffix.lower() in (".tif", ".tiff") and vs is None:
        raise InputError(f"{p}: {where}: TIFF volume {vol.name} needs voxel_size_mm = [sx, sy, sz]")
    return BoneSpec(name=name, volume_path=vol, mesh_path=mesh, mask_path=mask, voxel_size_mm=vs)


def load_trial(path) -> Trial:
    """Read and validate a trial (``path`` = trial.toml or the folder holding it).

    Raises
    ------
    InputError
        One line naming the file and the problem: missing file, invalid TOML,
        wrong format string, unknown or missing key, bad name/side/frame rate,
        duplicate camera or bone names, unreadable calibration or frames,
        radiograph size different from the calibration's image size.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "trial.toml"
    if not p.is_file():
        raise InputError(f"{p}: trial file not found")
    p = p.resolve()
    root = p.parent
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a UTF-8 text file") from None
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

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"non-finite number {f} cannot be written")
        return repr(f)
    if isinstance(v, (str, os.PathLike)):
        return json.dumps(str(v) if isinstance(v, str) else Path(v).as_posix())
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {type(v).__name__} to TOML")


def _rel(root: Path, v) -> str:
    """Path-like -> posix string relative to ``root`` when absolute."""
    q = Path(v)
    if q.is_absolute():
        try:
            q = Path(os.path.relpath(q, root))
        except ValueError:  # other drive (Windows)
            pass
    return q.as_posix()


_FLOAT_KEYS = {"frame_rate_hz", "first_frame_time_s"}
_PATH_KEYS = {"calibration", "frames", "volume", "mesh", "mask"}
_CAM_ORDER = ["name", "calibration", "frames", "frame_rate_hz", "first_frame_time_s"]
_BONE_ORDER = ["name", "volume", "mesh", "mask", "voxel_size_mm"]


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
        elif k == "voxel_size_mm":
            v = [float(x) for x in v]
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
    bones : dicts with keys name, volume, mesh [, mask, voxel_size_mm].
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

def problems(trial: Trial) -> list[str]:
    """Non-fatal findings about a loaded trial, one line each (empty = none).

    Checks: cameras with different frame counts; a multi-camera timeline that is
    neither synchronous nor interleaved; volume without bone-like HU (max < 300);
    mask with no voxel set; mesh not inside its volume's bounds (beyond one voxel);
    mesh not watertight. Loads volumes and meshes (cached on the trial).
    """
    out: list[str] = []
    counts = {c.name: len(trial.frames(c.name)) for c in trial.cameras}
    if len(set(counts.values())) > 1:
        out.append("cameras have different frame counts: "
                   + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if len(trial.cameras) > 1:
        tl = trial.timeline()
        if not tl.is_synchronous and not tl.is_interleaved:
            n_multi = int(np.sum(tl.n_cameras_per_instant > 1))
            out.append(f"timeline is neither synchronous nor interleaved: {n_multi} of {tl.n_instants} "
                       f"instants imaged by several cameras")
    for b in trial.bones:
        vol = trial.load_volume(b.name)
        mesh = trial.load_mesh(b.name)
        vmax = float(vol.voxels_hu.max()) if vol.voxels_hu.size else float("nan")
        if not vmax >= 300:
            out.append(f"bone {b.name}: volume {b.volume_path.name} max value {vmax:.0f} < 300: "
                       f"no bone-like HU (is it in Hounsfield units?)")
        if vol.mask is not None and not vol.mask.any():
            out.append(f"bone {b.name}: mask {b.mask_path.name} has no voxel set")
        ijk = vol.model_to_voxel(np.asarray(mesh.vertices, float))
        lo, hi = -1.0, np.array(vol.shape, float)  # one voxel of slack each side
        outside = np.any((ijk < lo) | (ijk > hi), axis=1)
        if outside.any():
            out.append(f"bone {b.name}: {int(outside.sum())} of {len(ijk)} mesh vertices lie outside the "
                       f"volume {b.volume_path.name} (mesh and volume in different frames?)")
        if not mesh.is_watertight:
            out.append(f"bone {b.name}: mesh {b.mesh_path.name} is not watertight")
    return out
