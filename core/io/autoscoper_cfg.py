"""Autoscoper trial configuration (``.cfg``): import (versions 1.0 to 1.2) and export.

Format, as Autoscoper's ``libautoscoper/src/Trial.cpp`` parses it: one
``Key value`` pair a line, key = text up to the first space; blank lines and
lines starting with ``#`` are skipped; backslashes in paths become ``/``. Keys:
``Version`` (missing = 1.0), ``mayaCam_csv`` and ``CameraRootDir`` (one each per
camera, matched by order), ``VolumeFile``, ``VolumeFlip`` (``fx fy fz`` 0/1,
default ``0 0 0``) and ``VoxelSize`` (``sx sy sz`` mm), matched to the volumes by
order; ``MeshFile`` (none, or one per volume; Autoscoper loads them only from
version 1.2, so kneetrack ignores them, with a warning, in 1.0/1.1);
``RenderResolution`` (``W H``, default 512 512) and ``OptimizationOffsets`` (6
numbers, default 0.1 each): the last one counts. ``TrackingFolder`` and
``FilterFolder`` (older Autoscoper keys) are kept but unused; other keys are
ignored with a warning.

Paths, per version exactly as Autoscoper resolves them: from version 1.1 a
relative path is relative to the cfg's folder; in 1.0 (and without a
``Version`` line) it is left relative, i.e. relative to the working directory.
Where a 1.0 path does not exist there but does in the cfg's folder, kneetrack
uses that and warns (one line); a path found nowhere is an InputError naming
the cfg, its line and the file.

Strictness beyond Autoscoper (which reads numbers with ``atoi``/``>>`` and
never complains): a malformed line, an unknown version (anything but 1.0-1.2),
a value count mismatch is an InputError naming the file and line.

What a cfg lacks (side, frame rate, which volume is the femur / tibia, HU
rescale, CT offsets of crops) comes from the **sidecar** ``NAME.kneetrack.toml``
next to ``NAME.cfg`` (or any ``*.kneetrack.toml`` whose ``cfg`` key names the
cfg; :func:`read_cfg_options` lists its keys) and from command-line options
over it. Used from the cfg: cameras, radiograph folders (frame times from the
frame numbers in the file names), volumes with their ``VoxelSize`` and
``VolumeFlip`` (applied as Autoscoper applies them) and pose files in
Autoscoper's volume frame (:mod:`core.io.tra`); ``MeshFile`` meshes (in that
frame too). Kept on the trial (``Trial.autoscoper``) and written back by
:func:`export_autoscoper`, but not used by kneetrack's tracking (it has no
equivalent): ``RenderResolution`` (kneetrack renders at the radiographs' own
resolution and its pyramid levels) and ``OptimizationOffsets`` (Autoscoper's
downhill-simplex start steps).
"""
from __future__ import annotations

import math
import os
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_write_text
from core.io.meshes import write_mesh
from core.io.toml_file import read_toml, toml_value
from core.io.tra import T_model_from_autoscoper, autoscoper_T_volume_from_voxel, write_tra
from core.io.volumes import tiff_shape, tiff_T_model_from_voxel

__all__ = ["CfgCamera", "CfgVolume", "AutoscoperConfig", "read_autoscoper_cfg", "cfg_to_trial_dict",
           "read_cfg_options", "check_cfg_options", "sidecar_path_for", "write_cfg_options", "cfg_trial_source",
           "effective_cfg_options", "merge_cfg_options",
           "export_autoscoper", "DEFAULT_FRAME_RATE_HZ", "SIDECAR_SUFFIX"]

#: File name ending of a cfg's sidecar (``NAME.kneetrack.toml`` next to ``NAME.cfg``).
SIDECAR_SUFFIX = ".kneetrack.toml"

#: Frame rate assumed when none is given (an Autoscoper cfg holds none).
DEFAULT_FRAME_RATE_HZ = 30.0


class CfgCamera(NamedTuple):
    """One camera: MayaCam calibration file and radiograph folder (absolute paths)."""

    calibration_path: Path
    frames_path: Path


class CfgVolume(NamedTuple):
    """One volume: file (absolute), flip per axis (0/1), voxel size (mm), its cfg line."""

    path: Path
    flip: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float]
    line: int = 0


@dataclass
class AutoscoperConfig:
    """A parsed Autoscoper ``.cfg``.

    Attributes
    ----------
    path : the cfg file (absolute).
    version : (major, minor); (1, 0) when the file has no ``Version`` key.
    has_version : whether the file has a ``Version`` line.
    cameras : list of CfgCamera (calibration_path, frames_path).
    volumes : list of CfgVolume (path, flip, voxel_size_mm, line).
    render_resolution : (W, H) px.
    optimization_offsets : 6 numbers (Autoscoper's optimiser step offsets).
    mesh_files : absolute paths, one per volume, or empty (always empty before 1.2:
        Autoscoper does not load them there).
    tracking_folder, filter_folder : as written (Autoscoper defaults otherwise).
    unknown_keys : keys Autoscoper would ignore.
    """

    path: Path
    version: tuple[int, int]
    cameras: list[CfgCamera]
    volumes: list[CfgVolume]
    render_resolution: tuple[int, int] = (512, 512)
    optimization_offsets: tuple[float, ...] = (0.1,) * 6
    mesh_files: list[Path] = field(default_factory=list)
    tracking_folder: str = "Tracking"
    filter_folder: str = "xParameters"
    unknown_keys: list[str] = field(default_factory=list)
    has_version: bool = True


# --- reading the cfg -------------------------------------------------------------

def _numbers(value: str, n: int, conv, p: Path, lineno: int, key: str):
    parts = value.split()
    if len(parts) != n:
        raise InputError(f"{p}:{lineno}: {key}: expected {n} numbers, got {value.strip()!r}")
    try:
        return tuple(conv(x) for x in parts)
    except ValueError:
        raise InputError(f"{p}:{lineno}: {key}: not a number in {value.strip()!r}") from None


def _int(x: str) -> int:
    f = float(x)
    if f != int(f):
        raise ValueError(x)
    return int(f)


def _parse_version(value: str, p: Path, lineno: int) -> tuple[int, int]:
    parts = value.strip().split(".")
    try:
        major = int(parts[0])
        minor = int(parts[1]) if len(parts) > 1 and parts[1] != "" else 0
    except ValueError:
        raise InputError(f"{p}:{lineno}: Version: expected e.g. 1.1, got {value.strip()!r}") from None
    return major, minor


def read_autoscoper_cfg(path, *, check_files: bool = False) -> AutoscoperConfig:
    """Parse an Autoscoper trial ``.cfg`` (versions 1.0-1.2).

    Parameters
    ----------
    path : the cfg file.
    check_files : also require every calibration, radiograph folder, volume and
        (1.2) mesh to exist (InputError naming the cfg, the line and the file).

    Returns
    -------
    AutoscoperConfig with absolute paths, resolved per the version rule (module
    docstring), including the 1.0 fallback to the cfg's folder (one warning).

    Raises
    ------
    InputError (file[:line] and the problem) for a missing cfg, an unsupported
    version, a malformed line (bad or missing numbers, empty path), no camera,
    camera and radiograph-folder counts that differ, no volume, a VoxelSize
    count that differs from the VolumeFile count, more VolumeFlip than volumes,
    a MeshFile count neither 0 nor that; with ``check_files`` a file not found.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: Autoscoper cfg file not found")
    p = Path(os.path.abspath(p))
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        text = p.read_text(encoding="latin-1")
    version = None
    cals, roots, vols, flips, sizes, meshes = [], [], [], [], [], []
    res, offs = [], []
    tracking, filt = "Tracking", "xParameters"
    unknown: list[str] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.replace("\r", "").replace("\n", "")
        if not line or line[0] == "#":
            continue
        key, _, value = line.partition(" ")
        value = value.strip()
        if key in ("mayaCam_csv", "CameraRootDir", "VolumeFile", "MeshFile"):
            if not value:
                raise InputError(f"{p}:{lineno}: {key}: empty path")
            v = value.replace("\\", "/")
            while len(v) > 1 and v.endswith("/") and not (len(v) == 3 and v[1] == ":"):
                v = v[:-1]
            {"mayaCam_csv": cals, "CameraRootDir": roots, "VolumeFile": vols, "MeshFile": meshes}[key].append(
                (v, lineno))
        elif key == "VolumeFlip":
            f = _numbers(value, 3, _int, p, lineno, key)
            if any(x not in (0, 1) for x in f):
                raise InputError(f"{p}:{lineno}: VolumeFlip: values must be 0 or 1, got {value!r}")
            flips.append(f)
        elif key == "VoxelSize":
            s = _numbers(value, 3, float, p, lineno, key)
            if not all(x > 0 and x < float("inf") for x in s):
                raise InputError(f"{p}:{lineno}: VoxelSize: must be 3 positive numbers, got {value!r}")
            sizes.append(s)
        elif key == "RenderResolution":
            r = _numbers(value, 2, _int, p, lineno, key)
            if min(r) <= 0:
                raise InputError(f"{p}:{lineno}: RenderResolution: must be positive, got {value!r}")
            res.append(r)
        elif key == "OptimizationOffsets":
            o = _numbers(value, 6, float, p, lineno, key)
            if not all(math.isfinite(x) for x in o):
                raise InputError(f"{p}:{lineno}: OptimizationOffsets: must be finite, got {value!r}")
            offs.append(o)
        elif key == "Version":
            version = _parse_version(value, p, lineno)
        elif key == "TrackingFolder":
            tracking = value
        elif key == "FilterFolder":
            filt = value
        else:
            unknown.append(key)
    has_version = version is not None
    if version is None:
        version = (1, 0)
    if version[0] != 1 or version[1] > 2:
        raise InputError(f"{p}: Autoscoper cfg version {version[0]}.{version[1]} is not supported (1.0-1.2)")
    if unknown:
        warnings.warn(f"{p}: ignoring unknown keys {', '.join(sorted(set(unknown)))}", stacklevel=2)
    if not cals:
        raise InputError(f"{p}: no camera (mayaCam_csv) in the cfg")
    if len(cals) != len(roots):
        raise InputError(f"{p}: {len(cals)} mayaCam_csv but {len(roots)} CameraRootDir (they must match)")
    if not vols:
        raise InputError(f"{p}: no VolumeFile in the cfg")
    if len(vols) != len(sizes):
        raise InputError(f"{p}: {len(vols)} VolumeFile but {len(sizes)} VoxelSize (they must match)")
    if len(flips) > len(vols):
        raise InputError(f"{p}: {len(flips)} VolumeFlip for {len(vols)} VolumeFile")
    if meshes and len(meshes) != len(vols):
        raise InputError(f"{p}: {len(meshes)} MeshFile for {len(vols)} VolumeFile (one per volume, or none)")
    if meshes and version < (1, 2):
        warnings.warn(f"{p}: MeshFile lines ignored: Autoscoper loads meshes from version 1.2 only (file says "
                      f"{version[0]}.{version[1]}); surfaces are made from the volumes", stacklevel=2)
        meshes = []

    cfg_dir = p.parent
    cwd = Path.cwd()
    fallback: list[str] = []

    def res_path(item, key: str, must_exist: bool) -> Path:
        v, lineno = item
        q = Path(v)
        if q.is_absolute():
            if must_exist and not q.exists():
                raise InputError(f"{p}:{lineno}: {key} {v}: not found")
            return Path(os.path.normpath(q))
        if version >= (1, 1):
            r = Path(os.path.normpath(cfg_dir / q))
            if must_exist and not r.exists():
                raise InputError(f"{p}:{lineno}: {key} {v}: not found (looked in the cfg's folder: {r})")
            return r
        r = Path(os.path.normpath(cwd / q))  # 1.0: relative to the working directory, as Autoscoper
        if r.exists():
            return r
        alt = Path(os.path.normpath(cfg_dir / q))
        if alt.exists():
            fallback.append(v)
            return alt
        if must_exist:
            raise InputError(f"{p}:{lineno}: {key} {v}: not found in the working directory ({r}) nor in the "
                             f"cfg's folder ({alt})")
        return r

    cameras = [CfgCamera(res_path(c, "mayaCam_csv", check_files), res_path(r, "CameraRootDir", check_files))
               for c, r in zip(cals, roots)]
    flips = flips + [(0, 0, 0)] * (len(vols) - len(flips))
    volumes = [CfgVolume(res_path(v, "VolumeFile", check_files), f, s, v[1]) for v, f, s in zip(vols, flips, sizes)]
    mesh_files = [res_path(m, "MeshFile", check_files) for m in meshes]
    if fallback:
        what = "no Version line" if not has_version else "Version 1.0"
        warnings.warn(f"{p}: {what}: Autoscoper resolves paths against the working directory ({cwd}), where "
                      f"{len(fallback)} of them do not exist (e.g. {fallback[0]}); using the cfg's folder instead "
                      f"(add 'Version 1.1' to make that the rule)", stacklevel=2)
    return AutoscoperConfig(
        path=p,
        version=version,
        cameras=cameras,
        volumes=volumes,
        render_resolution=res[-1] if res else (512, 512),
        optimization_offsets=offs[-1] if offs else (0.1,) * 6,
        mesh_files=mesh_files,
        tracking_folder=tracking,
        filter_folder=filt,
        unknown_keys=unknown,
        has_version=has_version,
    )


# --- the sidecar: what a cfg lacks -------------------------------------------------

_OPTION_KEYS = {"cfg", "name", "side", "frame_rate_hz", "first_frame_time_s", "camera_names", "frame_numbers",
                "femur", "tibia", "rescale_slope", "rescale_intercept", "mesh_threshold_hu", "volumes"}
_VOLUME_OPTION_KEYS = {"name", "rescale_slope", "rescale_intercept", "offset_mm", "mesh", "mask",
                       "mesh_threshold_hu"}
#: Bone roles the knee model knows; ``femur = VOLUME`` names that volume's bone so.
ROLES = ("femur", "tibia")


def sidecar_path_for(cfg_path) -> Path:
    """``NAME.kneetrack.toml`` next to ``NAME.cfg``."""
    p = Path(cfg_path)
    return p.with_name(p.stem + SIDECAR_SUFFIX)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_cfg_options(d: dict, where: str, base: Path | None = None) -> dict:
    """Validate cfg options (sidecar keys; :func:`read_cfg_options`) -> a normalised copy.

    ``where`` names the source in messages (the sidecar file, or "command line");
    relative paths (``cfg``, volumes' ``mesh`` / ``mask``) are made absolute
    against ``base`` when given. Raises InputError (one line) on an unknown key
    or a bad value.
    """
    if not isinstance(d, dict):
        raise InputError(f"{where}: options must be a table")
    out: dict = {}
    for k, v in d.items():
        if k not in _OPTION_KEYS:
            raise InputError(f"{where}: unknown key '{k}' (allowed: {', '.join(sorted(_OPTION_KEYS))})")
        if k in ("cfg", "name"):
            if not isinstance(v, str) or not v.strip():
                raise InputError(f"{where}: {k} must be a non-empty string, got {v!r}")
            out[k] = str(Path(os.path.normpath(base / v))) if (k == "cfg" and base is not None
                                                                 and not Path(v).is_absolute()) else v
        elif k == "side":
            if v not in ("right", "left"):
                raise InputError(f"{where}: side must be 'right' or 'left', got {v!r}")
            out[k] = v
        elif k == "frame_rate_hz":
            if not _is_num(v) or v <= 0:
                raise InputError(f"{where}: frame_rate_hz must be a finite number > 0, got {v!r}")
            out[k] = float(v)
        elif k == "first_frame_time_s":
            vals = v if isinstance(v, list) else [v]
            if not vals or not all(_is_num(x) for x in vals):
                raise InputError(f"{where}: first_frame_time_s must be a number or a list of numbers (one per "
                                 f"camera), got {v!r}")
            out[k] = [float(x) for x in vals] if isinstance(v, list) else float(v)
        elif k == "camera_names":
            if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
                raise InputError(f"{where}: camera_names must be a list of names, got {v!r}")
            out[k] = list(v)
        elif k == "frame_numbers":
            vals = v if isinstance(v, list) else [v]
            if not vals or any(x not in ("names", "order") for x in vals):
                raise InputError(f"{where}: frame_numbers must be 'names' or 'order' (or a list, one per camera), "
                                 f"got {v!r}")
            out[k] = list(v) if isinstance(v, list) else v
        elif k in ROLES:
            if not ((isinstance(v, str) and v.strip()) or (isinstance(v, int) and not isinstance(v, bool))):
                raise InputError(f"{where}: {k} must name a volume (file name, stem or 1-based index), got {v!r}")
            out[k] = v
        elif k in ("rescale_slope", "rescale_intercept", "mesh_threshold_hu"):
            if not _is_num(v) or (k == "rescale_slope" and v == 0):
                other = " other than 0" if k == "rescale_slope" else ""
                raise InputError(f"{where}: {k} must be a finite number{other}, got {v!r}")
            out[k] = float(v)
        elif k == "volumes":
            if not isinstance(v, dict):
                raise InputError(f"{where}: volumes must be a table of tables ([volumes.NAME])")
            vols = {}
            for vk, vd in v.items():
                w = f"{where}: volumes.{vk}"
                if not isinstance(vd, dict):
                    raise InputError(f"{w} must be a table")
                o = {}
                for kk, vv in vd.items():
                    if kk not in _VOLUME_OPTION_KEYS:
                        raise InputError(f"{w}: unknown key '{kk}' (allowed: {', '.join(sorted(_VOLUME_OPTION_KEYS))})")
                    if kk == "name":
                        if not isinstance(vv, str) or not vv:
                            raise InputError(f"{w}: name must be a non-empty string, got {vv!r}")
                        o[kk] = vv
                    elif kk in ("mesh", "mask"):
                        if not isinstance(vv, str) or not vv:
                            raise InputError(f"{w}: {kk} must be a path, got {vv!r}")
                        o[kk] = str(Path(os.path.normpath(base / vv))) if (base is not None
                                                                             and not Path(vv).is_absolute()) else vv
                    elif kk == "offset_mm":
                        if not isinstance(vv, list) or len(vv) != 3 or not all(_is_num(x) for x in vv):
                            raise InputError(f"{w}: offset_mm must be 3 finite numbers, got {vv!r}")
                        o[kk] = [float(x) for x in vv]
                    else:
                        if not _is_num(vv) or (kk == "rescale_slope" and vv == 0):
                            raise InputError(f"{w}: {kk} must be a finite number, got {vv!r}")
                        o[kk] = float(vv)
                vols[str(vk)] = o
            out[k] = vols
    return out


def read_cfg_options(path) -> dict:
    """Read a sidecar ``*.kneetrack.toml`` -> validated options.

    Keys (all optional)::

        cfg = "wrist.cfg"                # the cfg, relative to this file (default: NAME.cfg beside NAME.kneetrack.toml)
        name = "wrist"                   # trial name (default: the cfg's stem)
        side = "right"                   # "right" | "left" (default right)
        frame_rate_hz = 250.0            # every camera (default 30, with a warning)
        first_frame_time_s = [0.0, 0.0]  # per camera, or one number for all (default 0)
        camera_names = ["cam1", "cam2"]  # default cam1, cam2, ...
        frame_numbers = "names"          # "names": times from the numbers in the file names (default); "order";
                                         # or a list, one per camera
        femur = "rad_dcm_cropped"        # the volume whose bone is the femur (file name, stem or 1-based index)
        tibia = 2                        # ... the tibia
        rescale_slope = 1.0              # every volume: HU = slope * value + intercept
        rescale_intercept = -1024.0
        mesh_threshold_hu = 150.0        # iso-value of surfaces made from the volumes

        [volumes.rad_dcm_cropped]        # one volume (file name, stem or 1-based index)
        name = "radius"                  # its bone's name (default: the stem; a role above wins)
        rescale_slope = 1.0              # ... over the defaults above
        rescale_intercept = -1024.0
        offset_mm = [0.0, 0.0, 0.0]      # its crop's offset in the CT (mm), so crops keep their relative pose
        mesh = "rad.stl"                 # a surface in Autoscoper's volume frame (as MeshFile)
        mask = "rad_mask.tif"            # a label stack on the volume's grid
        mesh_threshold_hu = 200.0

    Relative paths are relative to the sidecar's folder. Raises InputError
    naming the file on invalid TOML, an unknown key or a bad value.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: cfg options file not found")
    doc = read_toml(p, "cfg options file")
    return check_cfg_options(doc, str(p), Path(os.path.abspath(p)).parent)


def merge_cfg_options(base: dict, over: dict) -> dict:
    """``over`` on top of ``base`` (per-volume tables merged key by key)."""
    out = dict(base)
    for k, v in over.items():
        if k == "volumes":
            vols = {vk: dict(vd) for vk, vd in out.get("volumes", {}).items()}
            for vk, vd in v.items():
                vols.setdefault(vk, {}).update(vd)
            out["volumes"] = vols
        else:
            out[k] = v
    return out


_toml = toml_value            # one TOML writer (core.io.toml_file)


def write_cfg_options(path, options: dict, *, overwrite: bool = False) -> Path:
    """Write cfg options as a sidecar TOML (atomic); paths as given. Returns the path.

    An existing file with the same content is left alone (no error without ``overwrite``)."""
    p = Path(path)
    lines = ["# kneetrack options for an Autoscoper cfg (see README: Autoscoper cfg trials)"]
    for k in ("cfg", "name", "side", "frame_rate_hz", "first_frame_time_s", "camera_names", "frame_numbers",
              "femur", "tibia", "rescale_slope", "rescale_intercept", "mesh_threshold_hu"):
        if k in options and options[k] is not None:
            lines.append(f"{k} = {_toml(options[k])}")
    for vk, vd in options.get("volumes", {}).items():
        lines += ["", f"[volumes.{_toml(str(vk))}]"]
        lines += [f"{k} = {_toml(v)}" for k, v in vd.items()]
    text = "\n".join(lines) + "\n"
    tomllib.loads(text)
    if p.is_file() and p.read_text(encoding="utf-8") == text:
        return p
    atomic_write_text(p, text, overwrite=overwrite)
    return p


def _stem(p: Path) -> str:
    n = p.name
    for suf in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".tiff", ".tif"):
        if n.lower().endswith(suf):
            return n[: -len(suf)]
    return p.stem


def _safe_name(s: str) -> str:
    out = "".join(ch if ch.isalnum() or ch in "_.-" else "_" for ch in s).strip("._-")
    return out or "bone"


def _volume_index(spec, cfg: AutoscoperConfig, where: str) -> int:
    """0-based index of the cfg volume ``spec`` names (1-based index, file name, stem or default bone name)."""
    n = len(cfg.volumes)
    listing = ", ".join(f"{i + 1} {_stem(v.path)}" for i, v in enumerate(cfg.volumes))
    if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().isdigit()):
        i = int(spec)
        if 1 <= i <= n:
            return i - 1
        raise InputError(f"{cfg.path}: {where}: volume {spec} out of range (volumes: {listing})")
    s = str(spec).strip()
    for test in (lambda v: v.path.name == s, lambda v: _stem(v.path) == s, lambda v: _safe_name(_stem(v.path)) == s,
                 lambda v: v.path.name.lower() == s.lower() or _stem(v.path).lower() == s.lower()):
        hits = [i for i, v in enumerate(cfg.volumes) if test(v)]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise InputError(f"{cfg.path}: {where}: {s!r} names {len(hits)} volumes; use the 1-based index "
                             f"(volumes: {listing})")
    raise InputError(f"{cfg.path}: {where}: no volume {s!r} (volumes: {listing})")


def _is_tiff(p: Path) -> bool:
    return p.suffix.lower() in (".tif", ".tiff")


def cfg_to_trial_dict(cfg: AutoscoperConfig, trial_dir=None, *, options: dict | None = None,
                      name: str | None = None, side: str | None = None, frame_rate_hz: float | None = None,
                      first_frame_times_s=None, camera_names=None, mesh_paths=None) -> dict:
    """The trial an Autoscoper cfg describes, as arguments for :func:`core.io.trial.write_trial_toml`.

    Parameters
    ----------
    cfg : parsed cfg.
    trial_dir : folder the trial.toml will be in; paths are given relative to it.
        None: absolute paths.
    options : cfg options (:func:`read_cfg_options` keys: side, frame rate,
        roles, rescale, offsets, meshes, ...); the keyword arguments below win over them.
    name : trial name (default: the cfg's stem). side : 'right' | 'left' (default right).
    frame_rate_hz : frame rate of every camera (a cfg has none); None and none in
        ``options``: 30 Hz with a warning.
    first_frame_times_s : per camera, s (default 0 for all: synchronous).
    camera_names : default ``cam1``, ``cam2``, ...
    mesh_paths : per volume, a mesh in Autoscoper's volume frame (or None), over MeshFile.

    Returns
    -------
    dict with keys name, side, cameras, bones (``write_trial_toml(path, **d)``).
    Cameras time their frames by the frame numbers in the file names
    (``frame_numbers = "names"``). Bones are named from the volume file stems
    (made unique), ``femur`` / ``tibia`` for the volumes given those roles. A TIFF
    bone carries ``voxel_size_mm`` (VoxelSize), ``flip`` (VolumeFlip) and
    ``autoscoper_frame = true`` (its .tra files and mesh file in Autoscoper's
    volume frame); a bone without a mesh has none (made from the volume).

    Raises InputError naming the cfg on a role or volume option naming no
    volume, duplicate bone names, or a VolumeFlip on a non-TIFF volume.
    """
    o = dict(options or {})
    root = Path(os.path.abspath(trial_dir)) if trial_dir is not None else None
    rate = frame_rate_hz if frame_rate_hz is not None else o.get("frame_rate_hz")
    if rate is None:
        warnings.warn(f"{cfg.path}: an Autoscoper cfg has no frame rate; assuming {DEFAULT_FRAME_RATE_HZ:g} Hz "
                      f"(give frame_rate_hz in {sidecar_path_for(cfg.path).name} or --frame-rate)", stacklevel=2)
        rate = DEFAULT_FRAME_RATE_HZ
    n_cam = len(cfg.cameras)
    t0 = first_frame_times_s if first_frame_times_s is not None else o.get("first_frame_time_s", 0.0)
    t0s = list(t0) if isinstance(t0, (list, tuple, np.ndarray)) else [float(t0)] * n_cam
    names = list(camera_names) if camera_names is not None else o.get("camera_names",
                                                                       [f"cam{i + 1}" for i in range(n_cam)])
    fn = o.get("frame_numbers", "names")
    fns = list(fn) if isinstance(fn, list) else [fn] * n_cam
    if len(t0s) != n_cam or len(names) != n_cam or len(fns) != n_cam:
        raise InputError(f"{cfg.path}: {n_cam} cameras but {len(names)} camera names / {len(t0s)} first-frame times"
                         f" / {len(fns)} frame_numbers")
    meshes = list(cfg.mesh_files) if cfg.mesh_files else [None] * len(cfg.volumes)
    if mesh_paths is not None:
        meshes = [m if m is not None else meshes[i] for i, m in enumerate(list(mesh_paths))] + \
            meshes[len(list(mesh_paths)):]

    def rel(q) -> str:
        q = Path(q)
        if root is None or not q.is_absolute():
            return q.as_posix()
        try:
            return Path(os.path.relpath(q, root)).as_posix()
        except ValueError:  # another drive (Windows)
            return q.as_posix()

    cameras = [dict(name=n, calibration=rel(c.calibration_path), frames=rel(c.frames_path),
                    frame_rate_hz=float(rate), first_frame_time_s=float(t), frame_numbers=f)
               for n, c, t, f in zip(names, cfg.cameras, t0s, fns)]
    # per-volume options and roles
    per_vol: list[dict] = [{} for _ in cfg.volumes]
    for vk, vd in o.get("volumes", {}).items():
        per_vol[_volume_index(vk, cfg, f"volumes.{vk}")].update(vd)
    role_of: dict[int, str] = {}
    for role in ROLES:
        if role in o:
            i = _volume_index(o[role], cfg, role)
            if i in role_of:
                raise InputError(f"{cfg.path}: volume {cfg.volumes[i].path.name} is given two roles "
                                 f"({role_of[i]} and {role})")
            role_of[i] = role
    explicit = {i: role_of.get(i) or per_vol[i]["name"] for i in range(len(cfg.volumes))
                if i in role_of or "name" in per_vol[i]}
    if len(set(explicit.values())) != len(explicit):
        dup = sorted({n for n in explicit.values() if list(explicit.values()).count(n) > 1})
        raise InputError(f"{cfg.path}: two volumes would both be bone {dup[0]!r}")
    seen = set(explicit.values())
    bones = []
    for i, v in enumerate(cfg.volumes):
        if i in explicit:
            bn = explicit[i]
        else:  # the file's stem, made unique
            bn = base = _safe_name(_stem(v.path))
            k = 2
            while bn in seen:
                bn = f"{base}_{k}"
                k += 1
            seen.add(bn)
        tiff = _is_tiff(v.path)
        if any(v.flip) and not tiff:
            raise InputError(f"{cfg.path}:{v.line}: VolumeFile {v.path.name} has VolumeFlip "
                             f"{' '.join(map(str, v.flip))}, but only TIFF volumes can be flipped")
        b = dict(name=bn, volume=rel(v.path))
        mesh = per_vol[i].get("mesh") or meshes[i]
        if mesh is not None:
            b["mesh"] = rel(Path(mesh))
        if per_vol[i].get("mask"):
            b["mask"] = rel(Path(per_vol[i]["mask"]))
        if tiff:
            b["voxel_size_mm"] = [float(x) for x in v.voxel_size_mm]
        for key in ("rescale_slope", "rescale_intercept", "mesh_threshold_hu"):
            val = per_vol[i].get(key, o.get(key))
            if val is not None:
                b[key] = float(val)
        if tiff:
            if "offset_mm" in per_vol[i]:
                b["offset_mm"] = [float(x) for x in per_vol[i]["offset_mm"]]
            if any(v.flip):
                b["flip"] = [int(x) for x in v.flip]
            b["autoscoper_frame"] = True
        elif "offset_mm" in per_vol[i] and any(per_vol[i]["offset_mm"]):
            raise InputError(f"{cfg.path}: volumes.{i + 1}: offset_mm is for TIFF volumes only "
                             f"({v.path.name} carries its own origin)")
        bones.append(b)
    return dict(name=name or o.get("name") or _safe_name(cfg.path.stem), side=side or o.get("side", "right"),
                cameras=cameras, bones=bones)


def effective_cfg_options(path, cli_options: dict | None = None) -> tuple[Path, dict]:
    """(cfg path, options) for a cfg or a sidecar: the sidecar's options (the one next to
    the cfg when given a cfg), then ``cli_options`` over them (validated)."""
    p = Path(os.path.abspath(path))
    if not p.is_file():
        raise InputError(f"{p}: {'cfg options' if p.name.lower().endswith(SIDECAR_SUFFIX) else 'Autoscoper cfg'} "
                         f"file not found")
    if p.name.lower().endswith(SIDECAR_SUFFIX):
        opts = read_cfg_options(p)
        cfg_path = Path(opts.get("cfg") or p.with_name(p.name[: -len(SIDECAR_SUFFIX)] + ".cfg"))
        if not cfg_path.is_file():
            raise InputError(f"{p}: its cfg {cfg_path} not found (set cfg = \"...\")")
    else:
        cfg_path = p
        side = sidecar_path_for(p)
        opts = read_cfg_options(side) if side.is_file() else {}
        if "cfg" in opts and Path(opts["cfg"]).resolve() != p.resolve():
            raise InputError(f"{side}: names cfg {opts['cfg']}, not the {p.name} it sits beside")
    if cli_options:
        opts = merge_cfg_options(opts, check_cfg_options(cli_options, "command line"))
    return cfg_path, opts


def cfg_trial_source(path, cli_options: dict | None = None):
    """What :func:`core.io.trial.load_trial` needs to load a cfg (or a sidecar) as a trial.

    Returns (trial_path, root, doc, cfg): the file the trial is named by (the cfg,
    or the sidecar when given one), the folder relative paths start from, the
    trial.toml document (absolute paths) and the parsed cfg.
    """
    p = Path(os.path.abspath(path))
    cfg_path, opts = effective_cfg_options(p, cli_options)
    cfg = read_autoscoper_cfg(cfg_path, check_files=True)
    d = cfg_to_trial_dict(cfg, None, options=opts)
    doc = dict(format="kneetrack-trial/1", name=d["name"], side=d["side"], cameras=d["cameras"], bones=d["bones"])
    return p, cfg.path.parent, doc, cfg


# --- export --------------------------------------------------------------------

def _relpath(q: Path, base: Path) -> str:
    try:
        return Path(os.path.relpath(q, base)).as_posix()
    except ValueError:
        return Path(q).as_posix()


def _autoscoper_tiff(path: Path) -> bool:
    """A stack Autoscoper reads as it is: one sample per pixel, unsigned 8/16 bit."""
    import tifffile
    try:
        with tifffile.TiffFile(str(path)) as tf:
            pg = tf.pages[0]
            return pg.samplesperpixel == 1 and pg.dtype in (np.uint8, np.uint16)
    except Exception:
        return False


def _grid_for_export(A: np.ndarray, where: str):
    """(spacing (3,), flip (3,), axis_aligned) for writing a volume of voxel->model affine ``A``
    as a TIFF stack in its own voxel order.

    Autoscoper's frame of the stack is rigidly related to the model frame only when the
    flips make the handedness agree: an axis-aligned grid is flipped where its axis
    points backwards (kneetrack then re-reads it in the same model frame), another
    grid along x when its axes are left-handed."""
    s = np.linalg.norm(A[:3, :3], axis=0)
    R = A[:3, :3] / s
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5):
        raise InputError(f"{where}: the volume's grid is sheared; Autoscoper's TIFF stacks cannot hold it")
    if np.allclose(np.abs(R), np.eye(3), atol=1e-9):
        return s, tuple(int(R[a, a] < 0) for a in range(3)), True
    return s, ((1, 0, 0) if np.linalg.det(R) < 0 else (0, 0, 0)), False


def export_autoscoper(trial, out_dir, poses: dict | None = None, *, overwrite: bool = False) -> list[Path]:
    """Write an Autoscoper trial that opens the same data: ``NAME.cfg``, its sidecar and ``.tra`` files.

    Parameters
    ----------
    trial : core.io.trial.Trial (single plane or synchronous multi-view: Autoscoper
        shows frame i of every camera together).
    out_dir : folder to write into (created).
    poses : optional ``{bone: (N, 4, 4) T_world_from_model}`` (NaN = no pose),
        written as ``<bone>.tra`` in Autoscoper's volume frame (row-major, commas:
        Autoscoper's "matrix, rows, commas" import).
    overwrite : replace existing files.

    Writes
    ------
    ``NAME.cfg`` (Version 1.2: calibrations and radiograph folders by relative path,
    ``VolumeFile``/``VolumeFlip``/``VoxelSize``, ``MeshFile``, ``RenderResolution``,
    ``OptimizationOffsets`` from the trial's cfg or Autoscoper's defaults);
    ``NAME.kneetrack.toml`` (side, frame rate, first-frame times, camera and bone
    names, rescale, offsets: kneetrack reopens the cfg as this trial);
    ``Models/<bone>.stl`` (the mesh in Autoscoper's volume frame);
    ``Models/<bone>.tif`` where the bone's volume is not an unsigned 8/16-bit
    TIFF stack Autoscoper reads (values HU + 1024 as uint16, zero outside a mask);
    ``Radiographs/<camera>/<camera>.NNNN.tif`` (16 bit, NNNN the frame number)
    where a camera's frames are not TIFF files; ``<bone>.tra``.

    Returns the files written. Raises InputError if the cameras are not
    synchronous or have different frame rates, or a volume's grid is sheared.
    """
    import tifffile

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    out = Path(os.path.abspath(out))
    tl = trial.timeline()
    if len(trial.cameras) > 1 and not tl.is_synchronous:
        raise InputError(f"{trial.path}: Autoscoper shows frame i of every camera together: the {tl.kind} "
                         f"timeline of this trial cannot be exported")
    rates = {c.frame_rate_hz for c in trial.cameras}
    if len(rates) > 1:
        raise InputError(f"{trial.path}: cameras with different frame rates cannot be exported to Autoscoper")
    name = _safe_name(trial.name)
    files: list[Path] = []
    cfg_lines = ["Version 1.2"]
    opts: dict = dict(cfg=f"{name}.cfg", name=trial.name, side=trial.side, frame_rate_hz=float(rates.pop()),
                      first_frame_time_s=[float(c.first_frame_time_s) for c in trial.cameras],
                      camera_names=list(trial.camera_names), volumes={})
    roots = []
    frame_numbers = []
    for c in trial.cameras:
        seq = trial.frames(c.name)
        cfg_lines.append(f"mayaCam_csv {_relpath(c.calibration_path, out)}")
        if not seq.is_video and all(p.suffix in (".tif", ".tiff") for p in seq.files):
            roots.append(_relpath(c.frames_path, out))   # Autoscoper reads the *.tif* files, sorted by name
            frame_numbers.append(c.frame_numbers)
            continue
        d = out / "Radiographs" / c.name
        nums = tl.camera_frame_numbers[c.name][tl.camera_frames[c.name] >= 0]
        idx = tl.camera_frames[c.name][tl.camera_frames[c.name] >= 0]
        width = max(4, len(str(int(nums.max())))) if len(nums) else 4   # name order = number order
        for i, n in zip(idx, nums):
            img = np.clip(np.round(np.asarray(seq[int(i)], float) * 65535.0), 0, 65535).astype(np.uint16)
            q = d / f"{c.name}.{int(n):0{width}d}.tif"
            if q.exists() and not overwrite:
                raise OutputExistsError(f"{q}: already exists (use --force / overwrite=True)")
            q.parent.mkdir(parents=True, exist_ok=True)
            tmp = q.with_name(q.name + ".part")
            tifffile.imwrite(str(tmp), img, photometric="minisblack")
            os.replace(tmp, q)
            files.append(q)
        roots.append(_relpath(d, out))
        frame_numbers.append("names")                       # the files carry the timeline's frame numbers
    opts["frame_numbers"] = frame_numbers[0] if len(set(frame_numbers)) == 1 else frame_numbers
    cfg_lines += [f"CameraRootDir {r}" for r in roots]
    mesh_lines = []
    for bi, b in enumerate(trial.bones):
        vol = trial.load_volume(b.name)
        vo: dict = {"name": b.name}
        use_file = (_is_tiff(b.volume_path) and b.mask_path is None and _autoscoper_tiff(b.volume_path))
        if use_file:
            shape = tiff_shape(b.volume_path)
            vs = tuple(float(x) for x in b.voxel_size_mm)
            flip = tuple(int(x) for x in b.flip)
            T_model_from_as = T_model_from_autoscoper(shape, vs, flip, b.offset_mm)
            vpath = b.volume_path
            for k in ("rescale_slope", "rescale_intercept"):
                if getattr(b, k) != (1.0 if k == "rescale_slope" else 0.0):
                    vo[k] = float(getattr(b, k))
            if any(b.offset_mm):
                vo["offset_mm"] = [float(x) for x in b.offset_mm]
        else:
            A = np.asarray(vol.T_model_from_voxel, float)
            vs_arr, flip, axis_aligned = _grid_for_export(A, f"{trial.path}: bone {b.name}")
            vs = tuple(float(x) for x in vs_arr)
            shape = vol.shape
            # stored = kneetrack's loaded order; Autoscoper's frame of it, then the model frame of it
            T_model_from_as = A @ np.linalg.inv(autoscoper_T_volume_from_voxel(shape, vs, flip))
            data = np.asarray(vol.voxels_hu, float) + 1024.0
            if vol.mask is not None:
                data = np.where(vol.mask, data, 0.0)
            data = np.clip(np.round(data), 0, 65535).astype(np.uint16)
            vpath = out / "Models" / f"{b.name}.tif"
            if vpath.exists() and not overwrite:
                raise OutputExistsError(f"{vpath}: already exists (use --force / overwrite=True)")
            vpath.parent.mkdir(parents=True, exist_ok=True)
            tmp = vpath.with_name(vpath.name + ".part")
            tifffile.imwrite(str(tmp), np.ascontiguousarray(np.transpose(data, (2, 1, 0))), photometric="minisblack")
            os.replace(tmp, vpath)
            files.append(vpath)
            vo["rescale_intercept"] = -1024.0
            if axis_aligned:  # kneetrack re-reads it in the same model frame
                T0 = tiff_T_model_from_voxel(shape, vs, flip)
                off = A[:3, 3] - T0[:3, 3]
                if np.any(np.abs(off) > 0):
                    vo["offset_mm"] = [float(x) for x in off]
        cfg_lines += [f"VolumeFile {_relpath(vpath, out)}", f"VolumeFlip {flip[0]} {flip[1]} {flip[2]}",
                      "VoxelSize " + " ".join(f"{x:.12g}" for x in vs)]
        mesh = trial.load_mesh(b.name).copy()
        mesh.apply_transform(np.linalg.inv(T_model_from_as))  # model -> Autoscoper's volume frame
        mp = out / "Models" / f"{b.name}.stl"
        write_mesh(mp, mesh, overwrite=overwrite)
        files.append(mp)
        mesh_lines.append(f"MeshFile {_relpath(mp, out)}")
        opts["volumes"][str(bi + 1)] = vo
        if poses is not None and b.name in poses:
            P = np.asarray(poses[b.name], float).reshape(-1, 4, 4) @ T_model_from_as
            tp = out / f"{b.name}.tra"
            write_tra(tp, P, overwrite=overwrite)
            files.append(tp)
    cfg_lines += mesh_lines
    ac = getattr(trial, "autoscoper", None)
    rw, rh = ac.render_resolution if ac is not None else (512, 512)
    offs = ac.optimization_offsets if ac is not None else (0.1,) * 6
    cfg_lines.append(f"RenderResolution {int(rw)} {int(rh)}")
    cfg_lines.append("OptimizationOffsets " + " ".join(f"{float(x):.12g}" for x in offs))
    for role in ROLES:
        if role in trial.bone_names:
            opts[role] = trial.bone_names.index(role) + 1
            opts["volumes"][str(trial.bone_names.index(role) + 1)].pop("name", None)
    cp = out / f"{name}.cfg"
    atomic_write_text(cp, "\n".join(cfg_lines) + "\n", overwrite=overwrite)
    files.insert(0, cp)
    sp = write_cfg_options(sidecar_path_for(cp), opts, overwrite=overwrite)
    files.insert(1, sp)
    return files
