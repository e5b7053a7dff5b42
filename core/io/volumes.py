"""CT volumes from NIfTI, NRRD, MHA/MHD, a DICOM series folder or a multi-page TIFF.

All readers return :class:`core.geometry.volume.Volume` with ``voxels_hu[i, j, k]`` and
``T_model_from_voxel`` (voxel index -> model mm):

- NIfTI (.nii, .nii.gz): nibabel; the affine exactly as ``nibabel.load(p).affine``
  (sform, else qform) -- the model frame the trial format defines. Data scaled by
  the header's slope/intercept (HU).
- NRRD (.nrrd, .nhdr), MetaImage (.mha, .mhd), DICOM series (a folder):
  SimpleITK physical coordinates as SimpleITK reports them (LPS for DICOM),
  ``T = [D @ diag(spacing) | origin]``; i, j, k = SimpleITK's x, y, z index
  (the ``GetArrayFromImage`` z, y, x array transposed).
- Multi-page TIFF (.tif, .tiff): pages are k, image columns i, rows j (row 0 =
  the first row stored, the top of each page); ``T = diag(voxel_size_mm)``
  with the origin at voxel (0, 0, 0) plus an optional ``offset_mm`` (so crops of
  one CT keep their relative pose). TIFF has no spacing of its own, so
  ``voxel_size_mm`` is required. ``flip`` (per axis i, j, k, 0/1) mirrors the
  voxel array on load, as Autoscoper's ``VolumeFlip`` does, before the frame is
  applied (:func:`tiff_T_model_from_voxel` gives the frame in the stored
  indices, flips included).

Values: as the file gives them (NIfTI and DICOM after their own rescale), then
``rescale_slope * value + rescale_intercept`` (default 1, 0): an 8/12/16-bit
TIFF stack is usually not HU (a 12-bit CT stored unsigned is typically
``value - 1024``).
"""
from __future__ import annotations

import contextlib
import locale
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_path
from core.io.library_noise import captured_stderr, reason
from core.geometry.volume import Volume

__all__ = ["read_volume", "write_volume_nifti", "volume_kind", "VOLUME_SUFFIXES", "tiff_shape",
           "tiff_T_model_from_voxel"]

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".tif", ".tiff")


def volume_kind(path) -> str:
    """'nifti', 'itk', 'dicom' or 'tiff' from the path (a folder is a DICOM series)."""
    p = Path(path)
    name = p.name.lower()
    if p.is_dir():
        return "dicom"
    if name.endswith(".nii") or name.endswith(".nii.gz"):
        return "nifti"
    if name.endswith((".nrrd", ".nhdr", ".mha", ".mhd")):
        return "itk"
    if name.endswith((".tif", ".tiff")):
        return "tiff"
    if name.endswith(".dcm"):
        return "dicom"
    raise InputError(f"{p}: unsupported volume format (expected .nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, "
                     f".tif/.tiff or a DICOM folder)")


def _check_voxel_size(voxel_size_mm, path) -> np.ndarray:
    try:
        v = np.asarray(voxel_size_mm, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"{path}: voxel_size_mm must be 3 numbers, got {voxel_size_mm!r}") from None
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise InputError(f"{path}: voxel_size_mm must be 3 positive numbers, got {list(v)}")
    return v


def _check_flip(flip, path) -> tuple[int, int, int]:
    try:
        f = tuple(int(x) for x in flip)
    except (TypeError, ValueError):
        raise InputError(f"{path}: flip must be 3 values 0 or 1, got {flip!r}") from None
    if len(f) != 3 or any(x not in (0, 1) for x in f):
        raise InputError(f"{path}: flip must be 3 values 0 or 1, got {flip!r}")
    return f


def tiff_shape(path) -> tuple[int, int, int]:
    """(I, J, K) = (columns W, rows H, pages D) of a TIFF stack, from its headers only."""
    import tifffile
    p = Path(path)
    try:
        with tifffile.TiffFile(str(p)) as tf:
            page = tf.pages[0]
            return int(page.imagewidth), int(page.imagelength), int(len(tf.pages))
    except Exception as exc:
        raise InputError(f"{p}: unreadable TIFF ({_one_line(exc)})") from None


def tiff_T_model_from_voxel(shape_ijk, voxel_size_mm, flip=(0, 0, 0), offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """kneetrack's model frame of a TIFF stack, in the *stored* voxel indices.

    Parameters
    ----------
    shape_ijk : (W, H, D): columns, rows, pages as stored.
    voxel_size_mm : (sx, sy, sz) mm.
    flip : (fx, fy, fz) 0/1, mirroring on load (Autoscoper's ``VolumeFlip``).
    offset_mm : (3,) mm added to every model coordinate.

    Returns
    -------
    (4, 4) ``T_model_from_voxel`` mapping stored (col i, row j, page k) to
    model mm: ``x = sx * i`` (``sx * (W - 1 - i)`` when flipped), likewise
    ``y`` with ``j``/H and ``z`` with ``k``/D, plus ``offset_mm``.
    :func:`read_volume` returns the array already mirrored, with
    ``diag(voxel_size_mm)`` + offset on the mirrored indices: the same frame.
    """
    n = np.asarray(shape_ijk, dtype=float).reshape(3)
    s = np.asarray(voxel_size_mm, dtype=float).reshape(3)
    f = np.asarray(flip, dtype=int).reshape(3)
    T = np.eye(4)
    for a in range(3):
        if f[a]:
            T[a, a] = -s[a]
            T[a, 3] = s[a] * (n[a] - 1.0)
        else:
            T[a, a] = s[a]
    T[:3, 3] += np.asarray(offset_mm, dtype=float).reshape(3)
    return T


@contextlib.contextmanager
def _keep_locale():
    """Restore the process locale afterwards (GDCM/ITK may switch it to "C",
    which makes later ``Path.read_text()`` calls decode as ASCII)."""
    saved = locale.setlocale(locale.LC_ALL)
    try:
        yield
    finally:
        with contextlib.suppress(locale.Error):
            locale.setlocale(locale.LC_ALL, saved)


def _one_line(exc: Exception) -> str:
    s = str(exc).strip().splitlines()
    return s[0] if s else type(exc).__name__


def _read_nifti(p: Path):
    import nibabel as nib
    try:
        img = nib.load(str(p))
        data = np.asarray(img.get_fdata(dtype=np.float32))
        A = np.asarray(img.affine, dtype=float)
    except Exception as exc:
        raise InputError(f"{p}: unreadable NIfTI file ({_one_line(exc)})") from None
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(f"{p}: expected a 3-D volume, got shape {data.shape}")
    return data, A


def _sitk_to_array_affine(img, p: Path):
    import SimpleITK as sitk
    if img.GetDimension() != 3:
        raise InputError(f"{p}: expected a 3-D volume, got {img.GetDimension()}-D")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"{p}: expected a scalar volume, got {img.GetNumberOfComponentsPerPixel()} components")
    arr = sitk.GetArrayFromImage(img)  # (z, y, x)
    data = np.ascontiguousarray(np.transpose(arr, (2, 1, 0)), dtype=np.float32)
    D = np.asarray(img.GetDirection(), dtype=float).reshape(3, 3)
    A = np.eye(4)
    A[:3, :3] = D @ np.diag(np.asarray(img.GetSpacing(), dtype=float))
    A[:3, 3] = np.asarray(img.GetOrigin(), dtype=float)
    return data, A


def _read_itk(p: Path):
    import SimpleITK as sitk
    try:
        with _keep_locale(), captured_stderr() as noise:      # MetaImage & co. print to stderr themselves
            img = sitk.ReadImage(str(p))
    except Exception as exc:
        why = reason(noise.text) or reason(str(exc)) or type(exc).__name__
        raise InputError(f"{p}: unreadable volume ({why})") from None
    return _sitk_to_array_affine(img, p)


def _read_dicom(p: Path):
    import SimpleITK as sitk
    folder = p if p.is_dir() else p.parent
    with _keep_locale():
        with captured_stderr() as noise:                      # GDCM prints warnings of its own
            try:
                return _read_dicom_series(sitk, folder)
            except InputError as exc:
                err = str(exc)
        raise InputError(err if not noise.text.strip() else f"{err} [{reason(noise.text, limit=100)}]")


def _read_dicom_series(sitk, folder: Path):
    if not any(q.is_file() for q in folder.iterdir()):
        raise InputError(f"{folder}: no DICOM series in this folder (it is empty)")
    try:
        ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder)) or ()
    except Exception as exc:
        raise InputError(f"{folder}: cannot scan for DICOM series ({_one_line(exc)})") from None
    if not ids:
        raise InputError(f"{folder}: no DICOM series in this folder")
    # The series with the most slices.
    files = max((sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), sid) for sid in ids), key=len)
    if len(ids) > 1:
        import warnings
        warnings.warn(f"{folder}: {len(ids)} DICOM series; reading the largest ({len(files)} slices)", stacklevel=3)
    try:
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(files)
        img = reader.Execute()
    except Exception as exc:
        raise InputError(f"{folder}: unreadable DICOM series ({_one_line(exc)})") from None
    return _sitk_to_array_affine(img, folder)


def _read_tiff(p: Path, voxel_size_mm):
    import tifffile
    if voxel_size_mm is None:
        raise InputError(f"{p}: a TIFF volume has no voxel size of its own; give voxel_size_mm = [sx, sy, sz]")
    v = _check_voxel_size(voxel_size_mm, p)
    try:
        arr = tifffile.imread(str(p))
    except Exception as exc:
        raise InputError(f"{p}: unreadable TIFF ({_one_line(exc)})") from None
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise InputError(f"{p}: expected a multi-page grayscale TIFF (pages, rows, columns), got shape {arr.shape}")
    data = np.ascontiguousarray(np.transpose(arr, (2, 1, 0)), dtype=np.float32)  # (col, row, page)
    A = np.eye(4)
    A[:3, :3] = np.diag(v)
    return data, A


def _read_any(p: Path, voxel_size_mm):
    kind = volume_kind(p)
    if kind != "dicom" and not p.is_file():
        raise InputError(f"{p}: volume file not found")
    if kind == "nifti":
        return _read_nifti(p)
    if kind == "itk":
        return _read_itk(p)
    if kind == "dicom":
        return _read_dicom(p)
    return _read_tiff(p, voxel_size_mm)


#: Plausible CT grids: at least this many voxels along each axis, voxels of this size (mm).
MIN_VOXELS_PER_AXIS = 2
VOXEL_MM_RANGE = (0.01, 10.0)


def _check_plausible(p: Path, data: np.ndarray, A: np.ndarray) -> None:
    """A bone's CT: 3-D with some extent along every axis, voxel sizes of a CT (mm).

    (Whether it holds bone-like HU is for the run to check: :func:`core.io.trial.check_for_run`;
    ``kneetrack info`` lists it as a problem.)"""
    if data.ndim != 3 or min(data.shape) < MIN_VOXELS_PER_AXIS:
        raise InputError(f"{p}: volume of {'x'.join(map(str, data.shape))} voxels is too small for a bone "
                         f"(at least {MIN_VOXELS_PER_AXIS} along each axis)")
    sp = np.linalg.norm(np.asarray(A, float)[:3, :3], axis=0)
    lo, hi = VOXEL_MM_RANGE
    if np.any(sp < lo) or np.any(sp > hi):
        raise InputError(f"{p}: voxel size {', '.join(f'{v:.4g}' for v in sp)} mm is not a CT's "
                         f"({lo:g}..{hi:g} mm; units in m or a missing spacing?)")


def read_volume(path, *, voxel_size_mm=None, mask_path=None, rescale_slope: float = 1.0,
                rescale_intercept: float = 0.0, offset_mm=None, flip=None) -> Volume:
    """Read a CT volume (format from the name; a folder is a DICOM series).

    Parameters
    ----------
    path : volume file or DICOM folder.
    voxel_size_mm : (3,) mm, required for TIFF; for other formats it must agree
        with the file's spacing (within 1e-3 mm) if given.
    mask_path : optional label volume on the same grid; non-zero = inside the bone
        (a TIFF mask gets the same ``flip``; it is never rescaled).
    rescale_slope, rescale_intercept : values become ``slope * value + intercept``
        (HU), after any scaling the file states itself.
    offset_mm : (3,) mm added to the model frame (TIFF only: other formats carry
        their own origin).
    flip : (3,) 0/1 per axis i, j, k: mirror the voxel array on load (TIFF only;
        Autoscoper's ``VolumeFlip``).

    Returns
    -------
    Volume
        ``voxels_hu`` (I, J, K) float32, ``T_model_from_voxel`` (4, 4), ``mask``.

    Raises
    ------
    InputError
        Missing or unreadable file, not 3-D, TIFF without voxel size,
        mask on a different grid, offset or flip for a non-TIFF volume,
        non-finite or zero rescale slope.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: volume file not found")
    kind = volume_kind(p)
    f = _check_flip(flip, p) if flip is not None else (0, 0, 0)
    if kind != "tiff" and any(f):
        raise InputError(f"{p}: flip is for TIFF volumes only (other formats carry their own orientation)")
    off = None
    if offset_mm is not None:
        try:
            off = np.asarray(offset_mm, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise InputError(f"{p}: offset_mm must be 3 numbers, got {offset_mm!r}") from None
        if not np.all(np.isfinite(off)):
            raise InputError(f"{p}: offset_mm must be 3 finite numbers, got {list(off)}")
        if kind != "tiff" and np.any(off != 0):
            raise InputError(f"{p}: offset_mm is for TIFF volumes only (other formats carry their own origin)")
    slope, intercept = float(rescale_slope), float(rescale_intercept)
    if not (np.isfinite(slope) and np.isfinite(intercept)) or slope == 0:
        raise InputError(f"{p}: rescale_slope must be finite and non-zero and rescale_intercept finite, "
                         f"got {rescale_slope!r}, {rescale_intercept!r}")
    data, A = _read_any(p, voxel_size_mm)
    if any(f):
        data = np.ascontiguousarray(np.flip(data, axis=tuple(a for a in range(3) if f[a])))
    if off is not None:
        A = A.copy()
        A[:3, 3] += off
    if slope != 1.0 or intercept != 0.0:
        data = (data * np.float32(slope) + np.float32(intercept)).astype(np.float32)
    if not np.all(np.isfinite(A)) or abs(np.linalg.det(A[:3, :3])) < 1e-12:
        raise InputError(f"{p}: degenerate voxel-to-model affine")
    if voxel_size_mm is not None and volume_kind(p) != "tiff":
        v = _check_voxel_size(voxel_size_mm, p)
        sp = np.linalg.norm(A[:3, :3], axis=0)
        if not np.allclose(v, sp, atol=1e-3):
            raise InputError(f"{p}: voxel_size_mm {list(v)} disagrees with the file's spacing "
                             f"{[round(float(s), 6) for s in sp]}")
    if not np.all(np.isfinite(data)):
        raise InputError(f"{p}: volume contains NaN or infinite values")
    _check_plausible(p, data, A)
    mask = None
    if mask_path is not None:
        mp = Path(mask_path)
        if not mp.exists():
            raise InputError(f"{mp}: mask file not found")
        mdata, mA = _read_any(mp, voxel_size_mm)
        if any(f) and volume_kind(mp) == "tiff":
            mdata = np.flip(mdata, axis=tuple(a for a in range(3) if f[a]))
        if off is not None and volume_kind(mp) == "tiff":
            mA = mA.copy()
            mA[:3, 3] += off
        if mdata.shape != data.shape:
            raise InputError(f"{mp}: mask shape {mdata.shape} differs from volume {p.name} shape {data.shape}")
        if not np.allclose(mA, A, atol=1e-4):
            raise InputError(f"{mp}: mask grid (affine) differs from volume {p.name}")
        mask = mdata != 0
    return Volume(data, A, mask=mask, source=str(p))


def write_volume_nifti(path, vol: Volume, *, overwrite: bool = False) -> None:
    """Write ``vol`` as NIfTI-1 (.nii or .nii.gz), float32 HU, affine as sform and qform.

    ``nibabel.load(path).affine`` reproduces ``vol.T_model_from_voxel``
    (sform is stored exactly; a sheared affine is kept in the sform). Atomic;
    refuses to replace an existing file unless ``overwrite``.
    """
    import nibabel as nib
    p = Path(path)
    name = p.name.lower()
    if not (name.endswith(".nii") or name.endswith(".nii.gz")):
        raise ValueError(f"{p}: NIfTI file name must end in .nii or .nii.gz")
    img = nib.Nifti1Image(np.asarray(vol.voxels_hu, dtype=np.float32), np.asarray(vol.T_model_from_voxel, float))
    img.header.set_xyzt_units("mm")
    img.set_sform(vol.T_model_from_voxel, code=1)
    img.set_qform(vol.T_model_from_voxel, code=1)
    suffix = ".nii.gz" if name.endswith(".nii.gz") else ".nii"
    with atomic_path(p, suffix=suffix, overwrite=overwrite) as tmp:
        nib.save(img, str(tmp))
