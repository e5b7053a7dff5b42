"""Autoscoper trial configuration (``.cfg``) import, versions 1.0 to 1.2.

Format (as Autoscoper's ``Trial.cpp`` parses it): one ``Key value`` pair a line,
key = text up to the first space; blank lines and lines starting with ``#`` are
skipped; backslashes in paths become ``/``. Keys: ``Version`` (missing = 1.0),
``mayaCam_csv`` and ``CameraRootDir`` (one each per camera, in the same order),
``VolumeFile``, ``VolumeFlip`` (``fx fy fz`` 0/1, default ``0 0 0``) and
``VoxelSize`` (``sx sy sz`` mm) per volume, ``MeshFile`` (1.2, one per volume),
``RenderResolution`` (``W H``, default 512 512; the last one counts),
``OptimizationOffsets`` (6 numbers, default 0.1 each; the last one counts),
``TrackingFolder``, ``FilterFolder``. From version 1.1 relative paths resolve
against the cfg's folder; in 1.0 against the current working directory (as
Autoscoper does). Unknown keys are ignored (listed in ``unknown_keys``).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from core.errors import InputError

__all__ = ["CfgCamera", "CfgVolume", "AutoscoperConfig", "read_autoscoper_cfg", "cfg_to_trial_dict"]


class CfgCamera(NamedTuple):
    """One camera: MayaCam calibration file and radiograph folder (absolute paths)."""

    calibration_path: Path
    frames_path: Path


class CfgVolume(NamedTuple):
    """One volume: file (absolute), flip per axis (0/1), voxel size (mm)."""

    path: Path
    flip: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float]


@dataclass
class AutoscoperConfig:
    """A parsed Autoscoper ``.cfg``.

    Attributes
    ----------
    path : the cfg file.
    version : (major, minor); (1, 0) when the file has no ``Version`` key.
    cameras : list of CfgCamera (calibration_path, frames_path).
    volumes : list of CfgVolume (path, flip, voxel_size_mm).
    render_resolution : (W, H) px.
    optimization_offsets : 6 numbers (Autoscoper's optimiser step offsets).
    mesh_files : absolute paths, empty or one per volume.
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


def _numbers(value: str, n: int, conv, p: Path, lineno: int, key: str):
    parts = value.split()
    if len(parts) < n:
        raise InputError(f"{p}:{lineno}: {key}: expected {n} numbers, got {value.strip()!r}")
    try:
        return tuple(conv(x) for x in parts[:n])
    except ValueError:
        raise InputError(f"{p}:{lineno}: {key}: not a number in {value.strip()!r}") from None


def _int(x: str) -> int:
    f = float(x)
    if f != int(f):
        raise ValueError(x)
    return int(f)


def read_autoscoper_cfg(path) -> AutoscoperConfig:
    """Parse an Autoscoper trial ``.cfg`` (versions 1.0-1.2).

    Paths come back absolute (resolved per the version rule); existence is
    not checked here. Raises InputError (file:line and the problem) for a
    missing file, an unsupported version, bad numbers, no camera, camera and
    radiograph-folder counts that differ, no volume, a VoxelSize count that
    differs from the VolumeFile count, or MeshFile count neither 0 nor that.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: Autoscoper cfg file not found")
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
            offs.append(_numbers(value, 6, float, p, lineno, key))
        elif key == "Version":
            parts = value.split(".")
            try:
                version = (int(parts[0]), int(parts[1]) if len(parts) > 1 and parts[1] else 0)
            except ValueError:
                raise InputError(f"{p}:{lineno}: Version: expected e.g. 1.1, got {value!r}") from None
        elif key == "TrackingFolder":
            tracking = value
        elif key == "FilterFolder":
            filt = value
        else:
            unknown.append(key)
    if version is None:
        version = (1, 0)
    if version[0] != 1 or version[1] > 2:
        raise InputError(f"{p}: Autoscoper cfg version {version[0]}.{version[1]} is not supported (1.0-1.2)")
    if unknown:
        warnings.warn(f"{p}: ignoring unknown keys {', '.join(sorted(set(unknown)))}", stacklevel=2)
    base = p.resolve().parent if version >= (1, 1) else Path.cwd()

    def res_path(v: str) -> Path:
        q = Path(v)
        return q if q.is_absolute() else Path(os.path.normpath(base / q))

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
        raise InputError(f"{p}: {len(meshes)} MeshFile for {len(vols)} VolumeFile (one per volume)")
    if meshes and version < (1, 2):
        warnings.warn(f"{p}: MeshFile is a version 1.2 key (file says {version[0]}.{version[1]})", stacklevel=2)
    flips = flips + [(0, 0, 0)] * (len(vols) - len(flips))
    return AutoscoperConfig(
        path=p,
        version=version,
        cameras=[CfgCamera(res_path(c), res_path(r)) for (c, _), (r, _) in zip(cals, roots)],
        volumes=[CfgVolume(res_path(v), f, s) for (v, _), f, s in zip(vols, flips, sizes)],
        render_resolution=res[-1] if res else (512, 512),
        optimization_offsets=offs[-1] if offs else (0.1,) * 6,
        mesh_files=[res_path(m) for m, _ in meshes],
        tracking_folder=tracking,
        filter_folder=filt,
        unknown_keys=unknown,
    )


def _stem(p: Path) -> str:
    n = p.name
    for suf in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".tiff", ".tif"):
        if n.lower().endswith(suf):
            return n[: -len(suf)]
    return p.stem


def _safe_name(s: str) -> str:
    out = "".join(ch if ch.isalnum() or ch in "_.-" else "_" for ch in s).strip("._-")
    return out or "bone"


#: Frame rate assumed when none is given (an Autoscoper cfg holds none).
DEFAULT_FRAME_RATE_HZ = 30.0


def cfg_to_trial_dict(cfg: AutoscoperConfig, trial_dir=None, *, name: str | None = None, side: str = "right",
                      frame_rate_hz: float | None = None, first_frame_times_s=None, camera_names=None,
                      mesh_paths=None) -> dict:
    """Arguments for :func:`core.io.trial.write_trial_toml` from an Autoscoper cfg.

    Parameters
    ----------
    cfg : parsed cfg.
    trial_dir : folder the trial.toml will be in; paths are given relative to it.
        None: absolute paths (``write_trial_toml`` writes them relative to
        wherever the file goes).
    name : trial name (default: the cfg's stem). side : 'right' | 'left'.
    frame_rate_hz : frame rate of every camera (a cfg has none); None: 30 Hz
        with a warning (edit trial.toml to the true rate).
    first_frame_times_s : per camera, s (default 0 for all: synchronous).
    camera_names : default ``cam1``, ``cam2``, ...
    mesh_paths : per volume, overrides/provides meshes (1.0/1.1 cfgs have none).

    Returns
    -------
    dict with keys name, side, cameras, bones (``write_trial_toml(path, **d)``).
    Bones are named from the volume file stems (made unique).

    Raises InputError if a volume is flipped (``VolumeFlip`` != 0 0 0: the
    trial format has no flip; flip the volume file first) or has no mesh.
    """
    root = Path(os.path.abspath(trial_dir)) if trial_dir is not None else None
    if frame_rate_hz is None:
        warnings.warn(f"{cfg.path}: an Autoscoper cfg has no frame rate; assuming {DEFAULT_FRAME_RATE_HZ} Hz "
                      f"(edit frame_rate_hz in trial.toml)", stacklevel=2)
        frame_rate_hz = DEFAULT_FRAME_RATE_HZ
    n_cam = len(cfg.cameras)
    t0s = list(first_frame_times_s) if first_frame_times_s is not None else [0.0] * n_cam
    names = list(camera_names) if camera_names is not None else [f"cam{i + 1}" for i in range(n_cam)]
    if len(t0s) != n_cam or len(names) != n_cam:
        raise ValueError(f"{cfg.path}: {n_cam} cameras but {len(names)} names / {len(t0s)} start times")
    meshes = list(mesh_paths) if mesh_paths is not None else list(cfg.mesh_files)

    def rel(q: Path) -> str:
        q = Path(q)
        if root is None or not q.is_absolute():
            return q.as_posix()
        try:
            return Path(os.path.relpath(q, root)).as_posix()
        except ValueError:  # another drive (Windows)
            return q.as_posix()

    cameras = [dict(name=n, calibration=rel(c.calibration_path), frames=rel(c.frames_path),
                    frame_rate_hz=float(frame_rate_hz), first_frame_time_s=float(t))
               for n, c, t in zip(names, cfg.cameras, t0s)]
    bones, seen = [], set()
    for i, v in enumerate(cfg.volumes):
        if any(v.flip):
            raise InputError(f"{cfg.path}: VolumeFile {v.path.name} has VolumeFlip {' '.join(map(str, v.flip))}; "
                             f"kneetrack-trial/1 has no flip: write a flipped volume file first")
        if i >= len(meshes) or meshes[i] is None:
            raise InputError(f"{cfg.path}: VolumeFile {v.path.name} has no MeshFile (give mesh_paths)")
        bn = base = _safe_name(_stem(v.path))
        k = 2
        while bn in seen:
            bn = f"{base}_{k}"
            k += 1
        seen.add(bn)
        b = dict(name=bn, volume=rel(v.path), mesh=rel(Path(meshes[i])))
        if v.path.suffix.lower() in (".tif", ".tiff"):
            b["voxel_size_mm"] = [float(x) for x in v.voxel_size_mm]
        bones.append(b)
    return dict(name=name or _safe_name(cfg.path.stem), side=side, cameras=cameras, bones=bones)
