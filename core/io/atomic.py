"""Atomic file writes: write to a temporary file beside the target, then rename."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from core.errors import OutputExistsError

__all__ = ["atomic_write_text", "atomic_write_bytes", "atomic_path"]


def _file_mode() -> int:
    """Permissions of a normally created file (0o666 minus the umask); mkstemp uses 0o600."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _check(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: already exists (use --force / overwrite=True to replace it)")


def atomic_write_bytes(path, data: bytes, *, overwrite: bool = False) -> None:
    """Write ``data`` to ``path`` atomically; refuse to replace unless ``overwrite``."""
    p = Path(path)
    _check(p, overwrite)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        os.chmod(tmp, _file_mode())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path, text: str, *, overwrite: bool = False) -> None:
    """Write UTF-8 text atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


class atomic_path:
    """Context manager yielding a temporary path; renamed onto ``path`` on success.

    For writers that need a file name (nibabel, trimesh, cv2)::

        with atomic_path(out, suffix=".nii.gz", overwrite=False) as tmp:
            nib.save(img, tmp)
    """

    def __init__(self, path, *, suffix: str = "", overwrite: bool = False):
        self.path = Path(path)
        self.suffix = suffix or "".join(self.path.suffixes)
        self.overwrite = overwrite

    def __enter__(self) -> Path:
        _check(self.path, self.overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.suffix, dir=self.path.parent)
        os.close(fd)
        os.chmod(tmp, _file_mode())
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
        return False
