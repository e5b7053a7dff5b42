"""MayaCam 2.0 (.txt) and MayaCam 1.0 (.csv) camera calibrations.

MayaCam 2.0 (XMALab writes it, Autoscoper reads it)::

    image size
    W,H
    <blank>
    camera matrix
    fx,0,cx
    0,fy,cy
    0,0,1
    <blank>
    rotation
    r11,r12,r13    (3 rows, x_cam = R @ X_world + t)
    <blank>
    translation
    tx             (3 lines)
    ty
    tz

MayaCam 1.0: five comma-separated lines of three numbers:

1. source (camera) position in world,
2. rotation angles a, b, c in degrees of the camera frame
   ``M = Rz(c) @ Ry(b) @ Rx(a)`` (intrinsic z, then y, then x), where M's columns
   are the camera's right, up and backward axes in world (OpenGL style,
   ``M = R.T @ diag(1, -1, -1)``),
3. image-plane position (informative; Autoscoper recomputes it),
4. ``u0 + 1, v0 + 1, Z``: 1-based principal point with v measured from the
   bottom (``v0 = H - 1 - cy``), ``Z = -(fx + fy) / 2``,
5. ``scale, W, H``.

MayaCam 1.0 holds one focal length and no skew: writing a camera with
``fx != fy`` keeps their mean (a warning says by how much).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.camera import Camera
from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["read_calibration", "read_mayacam2", "write_mayacam2",
           "read_mayacam1", "write_mayacam1"]

_FLIP = np.diag([1.0, -1.0, -1.0])


def _text(p: Path) -> str:
    """The calibration file's text, or a one-line InputError (missing, a folder, not text)."""
    if p.is_dir():
        raise InputError(f"{p}: is a folder, not a calibration file")
    if not p.is_file():
        raise InputError(f"{p}: calibration file not found" if not p.is_symlink() else f"{p}: broken symbolic link")
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text calibration file (not UTF-8)") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the calibration file ({exc.strerror or exc})") from None


def read_calibration(path, name: str = "") -> Camera:
    """Read a MayaCam 2.0 or 1.0 file (detected from its first line).

    Both readers check the exact layout (number of lines and of values per
    line, nothing after the last section), that every number is finite, the
    rotation is proper (orthonormal, det +1), focal lengths are positive, the
    image size is a positive integer and the principal point lies inside or
    near the image (at most half an image outside it).
    """
    p = Path(path)
    lines = [ln for ln in _text(p).splitlines() if ln.strip()]
    if not lines:
        raise InputError(f"{p}: empty calibration file")
    if lines[0].strip().lower() == "image size":
        return read_mayacam2(p, name)
    return read_mayacam1(p, name)


def _check_camera(p: Path, what: str, K: np.ndarray, W: float, H: float) -> None:
    """Plausibility of intrinsics: principal point inside the image or at most half an image outside."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (-0.5 * W <= cx <= 1.5 * W and -0.5 * H <= cy <= 1.5 * H):
        raise InputError(f"{p}: {what}: principal point ({cx:g}, {cy:g}) px lies far outside the "
                         f"{int(W)}x{int(H)} image")
    f = float(min(K[0, 0], K[1, 1]))
    if not 0.05 * max(W, H) <= f <= 1000.0 * max(W, H):
        raise InputError(f"{p}: {what}: focal length {f:g} px is implausible for a {int(W)}x{int(H)} image")


def _floats(line: str, n: int, path: Path, what: str) -> list[float]:
    parts = [x for x in line.replace(";", ",").split(",") if x.strip() != ""]
    if len(parts) != n:
        raise InputError(f"{path}: MayaCam {what}: expected {n} number{'s' if n > 1 else ''}, got {line.strip()!r}")
    try:
        vals = [float(x) for x in parts[:n]]
    except ValueError:
        raise InputError(f"{path}: MayaCam {what}: not a number in {line.strip()!r}") from None
    if not all(np.isfinite(vals)):
        raise InputError(f"{path}: MayaCam {what}: non-finite value in {line.strip()!r}")
    return vals


def read_mayacam2(path, name: str = "") -> Camera:
    """Read a MayaCam 2.0 calibration (.txt)."""
    p = Path(path)
    lines = [ln.strip() for ln in _text(p).splitlines()]
    sections: dict[str, list[str]] = {}
    key = None
    for ln in lines:
        if ln == "":
            key = None
            continue
        low = ln.lower()
        if low in ("image size", "camera matrix", "rotation", "translation"):
            if low in sections:
                raise InputError(f"{p}: MayaCam 2.0: section '{low}' appears twice")
            key = low
            sections[key] = []
        elif key is not None:
            sections[key].append(ln)
        else:
            raise InputError(f"{p}: MayaCam 2.0: unexpected line {ln!r}")
    for k, n in (("image size", 1), ("camera matrix", 3), ("rotation", 3), ("translation", 3)):
        if k not in sections or len(sections[k]) < n:
            raise InputError(f"{p}: MayaCam 2.0: section '{k}' missing or incomplete")
        if len(sections[k]) > n:
            raise InputError(f"{p}: MayaCam 2.0: section '{k}' has {len(sections[k])} lines, expected {n} "
                             f"(extra line {sections[k][n][:40]!r})")
    W, H = _floats(sections["image size"][0], 2, p, "image size")
    K = np.array([_floats(r, 3, p, "camera matrix") for r in sections["camera matrix"][:3]])
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise InputError(f"{p}: MayaCam 2.0: camera matrix must be upper-triangular with last row 0,0,1")
    R = np.array([_floats(r, 3, p, "rotation") for r in sections["rotation"][:3]])
    t = np.array([_floats(r, 1, p, "translation")[0] for r in sections["translation"][:3]])
    if W <= 0 or H <= 0 or W != int(W) or H != int(H):
        raise InputError(f"{p}: MayaCam 2.0: bad image size {W},{H}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise InputError(f"{p}: MayaCam 2.0: rotation is not a proper rotation matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{p}: MayaCam 2.0: focal lengths must be positive")
    _check_camera(p, "MayaCam 2.0", K, W, H)
    if not np.linalg.norm(t) < 1e5:
        raise InputError(f"{p}: MayaCam 2.0: translation {np.linalg.norm(t):.3g} mm is implausible")
    # Re-orthonormalise (files carry ~1e-9 rounding).
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return Camera(K, R, t, int(W), int(H), name or p.stem)


def _g(x: float) -> str:
    return repr(float(x))


def write_mayacam2(path, cam: Camera, *, overwrite: bool = False) -> None:
    """Write a MayaCam 2.0 calibration exactly as XMALab lays it out."""
    K, R, t = cam.K, cam.R, cam.t_mm
    rows = [
        "image size", f"{cam.width_px},{cam.height_px}", "",
        "camera matrix", *[",".join(_g(v) for v in K[i]) for i in range(3)], "",
        "rotation", *[",".join(_g(v) for v in R[i]) for i in range(3)], "",
        "translation", *[_g(v) for v in t], "",
    ]
    atomic_write_text(path, "\n".join(rows), overwrite=overwrite)


def read_mayacam1(path, name: str = "") -> Camera:
    """Read a MayaCam 1.0 calibration (.csv), as Autoscoper interprets it."""
    p = Path(path)
    lines = [ln for ln in _text(p).splitlines() if ln.strip()]
    if len(lines) != 5:
        raise InputError(f"{p}: MayaCam 1.0: expected 5 lines of 3 numbers, got {len(lines)} line(s)")
    pos = np.array(_floats(lines[0], 3, p, "1.0 camera position"))
    a, b, c = _floats(lines[1], 3, p, "1.0 rotation")
    _floats(lines[2], 3, p, "1.0 image plane")
    u0p1, v0p1, Z = _floats(lines[3], 3, p, "1.0 principal point")
    _scale, W, H = _floats(lines[4], 3, p, "1.0 scale/size")
    if W != int(W) or H != int(H) or W < 0 or H < 0:
        raise InputError(f"{p}: MayaCam 1.0: image size {W:g},{H:g} must be whole positive numbers")
    W = int(W) or 1024          # 0 = Autoscoper's default size
    H = int(H) or 1024
    if not np.linalg.norm(pos) < 1e5:
        raise InputError(f"{p}: MayaCam 1.0: camera position {np.linalg.norm(pos):.3g} mm from the origin "
                         f"is implausible")
    if Z >= 0:
        raise InputError(f"{p}: MayaCam 1.0: focal term Z must be negative, got {Z}")
    M = Rotation.from_euler("ZYX", [c, b, a], degrees=True).as_matrix()
    R = _FLIP @ M.T  # M = R.T @ FLIP
    t = -R @ pos
    f = -Z
    cx = u0p1 - 1.0
    cy = (H - 1.0) - (v0p1 - 1.0)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    _check_camera(p, "MayaCam 1.0", K, W, H)
    return Camera(K, R, t, W, H, name or p.stem)


def write_mayacam1(path, cam: Camera, *, overwrite: bool = False) -> None:
    """Write a MayaCam 1.0 calibration (.csv) that Autoscoper reads as ``cam``."""
    fx, fy = cam.focal_length_px
    if abs(fx - fy) > 1e-9 * max(fx, fy) or abs(cam.K[0, 1]) > 1e-12:
        warnings.warn(f"{path}: MayaCam 1.0 holds one focal length and no skew; "
                      f"fx={fx:.4f}, fy={fy:.4f} written as their mean", stacklevel=2)
    W, H = cam.width_px, cam.height_px
    M = cam.R.T @ _FLIP
    with warnings.catch_warnings():  # gimbal lock (b = +-90 deg) still yields an exact matrix
        warnings.simplefilter("ignore", UserWarning)
        c, b, a = Rotation.from_matrix(M).as_euler("ZYX", degrees=True)
    pos = cam.source_world_mm
    Z = -0.5 * (fx + fy)
    cx, cy = cam.principal_point_px
    u0, v0 = cx, (H - 1.0) - cy
    scale = -1.5 * float(np.linalg.norm(pos)) / Z
    plane = (scale * (W / 2.0 - u0), scale * (H / 2.0 - v0), scale * Z)
    rows = [pos, (a, b, c), plane, (u0 + 1.0, v0 + 1.0, Z), (scale, W, H)]
    text = "\n".join(",".join(_g(v) for v in r) for r in rows) + "\n"
    atomic_write_text(path, text, overwrite=overwrite)
