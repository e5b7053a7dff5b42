"""Radiograph sequences: a folder of 8/16-bit TIFF/PNG frames or one video file.

Frames are read lazily (a small LRU cache holds the last few), so a long trial
never sits in memory whole. Every frame comes back as an (H, W) float32 image
in [0, 1] (8-bit / 255, 16-bit / 65535), row 0 = top row of the file,
grayscale (colour frames are converted with the usual luma weights).

Frame numbers: :func:`frame_number_from_name` reads the number Autoscoper /
XMALab style file names carry (``NAME.0138.tif``, ``NAME_0138.tif``,
``NAME0138.tif``: the digits that end the name before its extension);
:attr:`FrameSequence.frame_numbers` gives them for a folder whose every frame
has one, strictly increasing in name order (else None), so a trial can put
each frame at its own time (``core.io.timeline``).
"""
from __future__ import annotations

import os
import re
import struct
from concurrent.futures import ThreadPoolExecutor
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
import tifffile

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_write_bytes
from core.io.library_noise import captured_stderr, reason

__all__ = ["FrameSequence", "open_frames", "write_frames_png", "frame_number_from_name", "IMAGE_SUFFIXES",
           "VIDEO_SUFFIXES"]

IMAGE_SUFFIXES = (".tif", ".tiff", ".png")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".cine", ".mpg", ".mpeg", ".wmv", ".m4v")
_CACHE_FRAMES = 4
_TRAILING_DIGITS = re.compile(r"(\d+)$")


def frame_number_from_name(name: str) -> int | None:
    """Frame number of a file name: the digits ending its stem, e.g. ``cam1.0138.tif``,
    ``cam1_0138.tif``, ``cam10138.tif`` -> 138 (the whole digit run: ``cam10138`` is 10138
    only if nothing else separates them, so prefer a separator); None without digits."""
    stem = name
    low = name.lower()
    for suf in IMAGE_SUFFIXES:
        if low.endswith(suf):
            stem = name[: -len(suf)]
            break
    m = _TRAILING_DIGITS.search(stem)
    return int(m.group(1)) if m else None


def _to_unit_gray(img: np.ndarray, path) -> np.ndarray:
    """uint8/uint16/float image (H, W[, C]) -> (H, W) float32 in [0, 1].

    Integer images are divided by their type's maximum. Float images already
    in [0, 1] are kept; other float ranges (e.g. raw detector values 0..4000)
    are mapped linearly from [min, max] to [0, 1] (never clipped: the
    similarity is unaffected by a linear change of intensity). A frame with a
    NaN or infinite pixel is an InputError naming the file (a blank frame is
    for the run to check: :func:`core.io.trial.check_for_run`).
    """
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[0] in (3, 4) and a.shape[2] not in (3, 4):
        a = np.moveaxis(a, 0, -1)  # planar TIFF (C, H, W)
    if a.dtype == np.uint8:
        s = 255.0
    elif a.dtype == np.uint16:
        s = 65535.0
    elif a.dtype.kind == "f":
        s = 1.0
    elif a.dtype == bool:
        s = 1.0
    else:
        raise InputError(f"{path}: unsupported pixel type {a.dtype} (expected 8- or 16-bit)")
    with np.errstate(over="ignore", invalid="ignore"):     # float64 beyond float32: inf, refused below
        a = a.astype(np.float32) / np.float32(s)
    if a.ndim == 3:
        if a.shape[2] not in (3, 4):
            raise InputError(f"{path}: unsupported image with {a.shape[2]} channels")
        a = a[:, :, :3] @ np.array([0.299, 0.587, 0.114], dtype=np.float32)  # RGB order
    if a.ndim != 2:
        raise InputError(f"{path}: expected a 2-D image, got shape {a.shape}")
    if a.size == 0:
        raise InputError(f"{path}: empty image (0 pixels)")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: image has {int(np.sum(~np.isfinite(a)))} NaN or infinite pixel(s)")
    lo, hi = float(a.min()), float(a.max())
    if (lo < 0.0 or hi > 1.0) and hi > lo:          # float data in another range: linear, not clipped
        a = ((a - np.float32(lo)) / np.float32(hi - lo)).astype(np.float32)
    return np.clip(a, 0.0, 1.0, out=a)


def _read_image(path: Path) -> np.ndarray:
    """One frame file -> (H, W) float32 in [0, 1]; InputError naming the file."""
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            try:
                with tifffile.TiffFile(path) as tf:
                    a = tf.pages[0].asarray()
                return _to_unit_gray(a, path)  # tifffile gives RGB order
            except (ValueError, NotImplementedError, KeyError):
                pass  # e.g. LZW without imagecodecs: OpenCV's libtiff reads it
        with captured_stderr() as noise:          # libpng / libtiff warnings
            a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except InputError:
        raise
    except Exception as exc:  # corrupt file: one line naming it
        raise InputError(f"{path}: unreadable image ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if a is None:
        why = reason(noise.text, limit=100)
        raise InputError(f"{path}: unreadable image ({why or 'corrupt, truncated or not an image'})")
    if a.ndim == 3:
        a = a[:, :, 2::-1] if a.shape[2] >= 3 else a  # BGR(A) -> RGB
    return _to_unit_gray(a, path)


def _image_shape_hw(path: Path) -> tuple[int, int]:
    """(H, W) from the file header without decoding the pixels."""
    suf = path.suffix.lower()
    try:
        if suf == ".png":
            with open(path, "rb") as fh:
                head = fh.read(24)
            if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
                raise InputError(f"{path}: not a valid PNG file")
            w, h = struct.unpack(">II", head[16:24])
            return int(h), int(w)
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            return int(page.imagelength), int(page.imagewidth)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: unreadable image header ({type(exc).__name__})") from None


def _raw_frame_stats(path: Path) -> tuple[tuple[int, int], float, float, int]:
    """((H, W), min, max, number of non-finite pixels) of a frame file's raw pixels; InputError naming it."""
    try:
        a = None
        if path.suffix.lower() in (".tif", ".tiff"):
            try:
                with tifffile.TiffFile(path) as tf:
                    a = tf.pages[0].asarray()
            except (ValueError, NotImplementedError, KeyError):
                a = None                       # e.g. LZW without imagecodecs: OpenCV's libtiff reads it
        if a is None:
            a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: unreadable image ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if a is None or a.size == 0:
        raise InputError(f"{path}: unreadable image (corrupt, truncated or not an image)")
    if a.ndim == 3 and a.shape[0] in (3, 4) and a.shape[2] not in (3, 4):
        a = np.moveaxis(a, 0, -1)             # planar TIFF (C, H, W)
    if a.ndim not in (2, 3):
        raise InputError(f"{path}: expected a 2-D image, got shape {a.shape}")
    bad = 0
    if a.dtype.kind == "f":
        fin = np.isfinite(a)
        bad = int(a.size - np.count_nonzero(fin))
        if bad:
            return (int(a.shape[0]), int(a.shape[1])), 0.0, 0.0, bad
    return (int(a.shape[0]), int(a.shape[1])), float(a.min()), float(a.max()), bad


class FrameSequence(Sequence):
    """Lazy, read-only sequence of radiographs.

    ``seq[i]`` -> (H, W) float32 in [0, 1]; ``len(seq)`` frames; ``shape_hw``
    = (H, W); ``names`` frame names (file names, or ``"<video>#i"``);
    ``source`` the folder or video file. Negative indices count from the end.
    """

    def __init__(self, source, *, cache_frames: int = _CACHE_FRAMES):
        self.source = Path(source)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = max(1, int(cache_frames))
        self._cap = None
        self._next_pos = None
        if self.source.is_dir():
            files = sorted((p for p in self.source.iterdir()
                            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")),
                           key=lambda p: p.name)
            if not files:
                raise InputError(f"{self.source}: no .tif/.tiff/.png frames in this folder")
            self.files: list[Path] | None = files
            self.is_video = False
            self._n = len(files)
            self._shape_hw = _image_shape_hw(files[0])
            self.names = [p.name for p in files]
        elif self.source.is_file() and self.source.suffix.lower() in IMAGE_SUFFIXES:
            raise InputError(f"{self.source}: a single image; give the folder holding the frames "
                             f"(or a video file)")
        elif self.source.is_file():
            self.files = None
            self.is_video = True
            cap = self._open_capture()
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if n <= 0 or w <= 0 or h <= 0:
                self.close()
                raise InputError(f"{self.source}: video has no frames (or its frame count is unknown)")
            self._n = n
            self._shape_hw = (h, w)
            self.names = [f"{self.source.name}#{i}" for i in range(n)]
        else:
            raise InputError(f"{self.source}: radiograph folder or video not found")

    # --- Sequence protocol -------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        i = int(i)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"{self.source}: frame {i} out of range (0..{self._n - 1})")
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        img = self._read_video(i) if self.is_video else self._read_file(i)
        img.setflags(write=False)
        self._cache[i] = img
        while len(self._cache) > self._cache_frames:
            self._cache.popitem(last=False)
        return img

    @property
    def shape_hw(self) -> tuple[int, int]:
        """(H, W) of every frame, px."""
        return self._shape_hw

    @property
    def frame_numbers(self) -> np.ndarray | None:
        """(N,) int64 frame numbers from the file names (:func:`frame_number_from_name`), or
        None: a video, a frame without a number, or numbers not strictly increasing in
        name order (then the file order is all there is)."""
        if self.files is None:
            return None
        nums = [frame_number_from_name(p.name) for p in self.files]
        if any(n is None for n in nums):
            return None
        a = np.asarray(nums, dtype=np.int64)
        if len(a) > 1 and not np.all(np.diff(a) > 0):
            return None
        return a

    @property
    def frame_numbers_problem(self) -> str | None:
        """Why :attr:`frame_numbers` is None although some file names carry numbers (else None)."""
        if self.files is None:
            return None
        nums = [frame_number_from_name(p.name) for p in self.files]
        have = [n for n in nums if n is not None]
        if not have or self.frame_numbers is not None:
            return None
        if len(have) < len(nums):
            return f"{len(nums) - len(have)} of {len(nums)} frame file names carry no frame number"
        return "frame numbers in the file names do not increase in name order (pad them with zeros)"

    def __repr__(self) -> str:
        return f"FrameSequence({str(self.source)!r}, n={self._n}, shape_hw={self._shape_hw})"

    # --- checks ------------------------------------------------------------
    def check_sizes(self) -> None:
        """Raise InputError naming the first frame whose size differs (headers only)."""
        if self.is_video:
            return
        for p in self.files:
            hw = _image_shape_hw(p)
            if hw != self._shape_hw:
                raise InputError(f"{p}: frame size {hw[1]}x{hw[0]} differs from the first frame's "
                                 f"{self._shape_hw[1]}x{self._shape_hw[0]} (W x H)")

    def check_frames(self, indices: Iterable[int] | None = None, *, threads: int | None = None) -> int:
        """Read every frame (or ``indices``) once and raise InputError naming the first bad one.

        Bad: unreadable, of another size, a NaN or infinite pixel, or blank (every pixel the
        same value: an all-black, all-white or constant frame, on which nothing can be
        registered). Files are decoded to their raw pixels only (no conversion), by
        ``threads`` threads (default: up to 4; the decoders release the GIL); a video is
        decoded once, sequentially. Returns the number of frames checked.
        """
        idx = list(range(self._n)) if indices is None else sorted({int(i) % max(self._n, 1) for i in indices})
        if self.is_video:
            for i in idx:
                img = self._read_video(i)
                lo, hi = float(img.min()), float(img.max())
                if hi == lo:
                    raise InputError(f"{self.source}: frame {i} is a blank radiograph (every pixel {lo:g})")
            self.close()
            return len(idx)
        paths = [self.files[i] for i in idx]
        n_threads = max(1, min(4, os.cpu_count() or 1) if threads is None else int(threads))
        failed = None
        with captured_stderr(), ThreadPoolExecutor(n_threads) as pool:     # libpng / libtiff warnings
            results = pool.map(_raw_frame_stats, paths)
            p = paths[0] if paths else None
            try:
                for i, p in zip(idx, paths):
                    self._check_stats(i, p, *next(results))
            except InputError as exc:
                failed = (p, exc)
        if failed is not None:
            if "unreadable" in str(failed[1]):
                _read_image(failed[0])    # again, outside the capture: its message has the library's reason
            raise failed[1]
        return len(idx)

    def _check_stats(self, i: int, p: Path, hw, lo: float, hi: float, bad: int) -> None:
        """InputError naming frame file ``p`` (index ``i``) when its raw statistics show a bad frame."""
        if hw != self._shape_hw:
            raise InputError(f"{p}: frame size {hw[1]}x{hw[0]} differs from the first frame's "
                             f"{self._shape_hw[1]}x{self._shape_hw[0]} (W x H)")
        if bad:
            raise InputError(f"{p}: image has {bad} NaN or infinite pixel(s)")
        if hi == lo:
            raise InputError(f"{p}: blank radiograph (every pixel {lo:g}), frame {i} of {self.source.name}")

    # --- readers -----------------------------------------------------------
    def _read_file(self, i: int) -> np.ndarray:
        p = self.files[i]
        img = _read_image(p)
        if img.shape != self._shape_hw:
            raise InputError(f"{p}: frame size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                             f"{self._shape_hw[1]}x{self._shape_hw[0]} (W x H)")
        return img

    def _open_capture(self):
        with captured_stderr() as noise:          # FFmpeg / OpenCV's own AVI parser print to stderr
            cap = cv2.VideoCapture(str(self.source))
            ok = cap.isOpened()
        if not ok:
            why = reason(noise.text, limit=100)
            raise InputError(f"{self.source}: not a readable video file" + (f" ({why})" if why else ""))
        self._cap = cap
        self._next_pos = 0
        return cap

    def _read_video(self, i: int) -> np.ndarray:
        cap = self._cap if self._cap is not None else self._open_capture()
        with captured_stderr() as noise:
            if self._next_pos != i:
                cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, frame = cap.read()
        if not ok or frame is None:
            self._next_pos = None
            why = reason(noise.text, limit=100)
            raise InputError(f"{self.source}: cannot read video frame {i}" + (f" ({why})" if why else ""))
        self._next_pos = i + 1
        if frame.ndim == 3:
            frame = frame[:, :, 2::-1]  # BGR -> RGB
        img = _to_unit_gray(frame, self.source)
        if img.shape != self._shape_hw:
            raise InputError(f"{self.source}: frame {i} size {img.shape[1]}x{img.shape[0]} differs from "
                             f"{self._shape_hw[1]}x{self._shape_hw[0]}")
        return img

    def close(self) -> None:
        """Release an open video capture (reopened on demand)."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None
            self._next_pos = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def open_frames(path) -> FrameSequence:
    """Open a folder of frames (sorted by file name) or a video file."""
    return FrameSequence(path)


def write_frames_png(folder, frames: Iterable[np.ndarray], *, overwrite: bool = False,
                     prefix: str = "frame_") -> list[Path]:
    """Write (H, W) uint8 or uint16 frames as ``<prefix>000000.png``, ... (each atomic).

    Refuses (OutputExistsError) if ``folder`` already holds frames, unless
    ``overwrite`` (then frames of the same name are replaced and stale
    ``<prefix>NNNNNN.png`` beyond the new count removed). Returns the paths.
    """
    d = Path(folder)
    if d.is_dir() and not overwrite:
        existing = [p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
        if existing:
            raise OutputExistsError(f"{d}: already holds {len(existing)} frames (use --force / overwrite=True)")
    d.mkdir(parents=True, exist_ok=True)
    out = []
    shape = None
    for i, f in enumerate(frames):
        a = np.asarray(f)
        if a.dtype not in (np.uint8, np.uint16) or a.ndim != 2:
            raise ValueError(f"{d}: frame {i}: expected (H, W) uint8 or uint16, got {a.dtype} {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"{d}: frame {i}: shape {a.shape} differs from the first frame's {shape}")
        ok, buf = cv2.imencode(".png", a)
        if not ok:
            raise ValueError(f"{d}: frame {i}: PNG encoding failed")
        p = d / f"{prefix}{i:06d}.png"
        atomic_write_bytes(p, buf.tobytes(), overwrite=overwrite)
        out.append(p)
    if overwrite:  # drop stale frames of an older, longer sequence of the same prefix
        keep = set(out)
        for q in d.glob(f"{prefix}[0-9][0-9][0-9][0-9][0-9][0-9].png"):
            if q not in keep:
                q.unlink()
    return out
