"""Output folders committed as a set: a folder is the complete old run or the complete new run.

A run writes every file into a temporary sibling folder ``.<OUT>.tmp-<pid>-<random>``
(made *before* the run starts, so an unwritable or invalid output folder is an
error before any work), writes the manifest ``run.json`` last, and then swaps
that folder into place in one step (Linux ``renameat2(RENAME_EXCHANGE)``; where
the file system cannot, two renames and a recovery that any later run or
reader performs: :func:`recover`). A kill at any moment (even ``kill -9``)
leaves ``OUT`` as it was or as the new run made it, never a mix; stale
temporary folders of dead processes are removed by the next run.

What the new folder holds: the new run's files, plus every file of the old
``OUT`` that is not a run output (hard links; e.g. notes, an Autoscoper cfg's
sidecar). With ``force`` the old run's outputs (those its manifest lists, or
for a folder without a manifest the names a run of this trial writes) are
replaced as a whole, so no ``tibia.tra`` of an older run stays beside a new
``femur.tra``.

An interrupted run (Ctrl-C, SIGTERM, a cancel) commits what it finished into
the sibling ``OUT.partial`` instead (its manifest says ``"status": "partial"``
and which instants were done); ``OUT`` itself is untouched. ``kneetrack track
--resume`` continues from it (:func:`read_partial`).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from core.errors import InputError

__all__ = ["MANIFEST", "RUN_FORMAT", "OutputFolder", "partial_dir", "recover", "read_manifest",
           "check_output_path", "exchange_or_replace", "verify_folder"]

#: The manifest, written last into a run's folder.
MANIFEST = "run.json"
RUN_FORMAT = "kneetrack-run/1"
PARTIAL_SUFFIX = ".partial"


def partial_dir(out_dir) -> Path:
    """``OUT.partial``: where an interrupted run keeps what it finished."""
    out_dir = Path(out_dir)
    return out_dir.with_name(out_dir.name + PARTIAL_SUFFIX)


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(str(folder), "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def check_output_path(out_dir) -> Path:
    """``out_dir`` as an absolute path after the checks that need no writing.

    Raises InputError (one line) when a component is too long for the file
    system, ``out_dir`` exists and is not a folder, or a parent is a file.
    """
    out = Path(out_dir)
    if str(out).strip() == "":
        raise InputError("--out: empty output folder name")
    out = Path(os.path.abspath(out))
    for part in out.parts[1:]:
        if len(part.encode("utf-8", "surrogateescape")) > 200:   # leaves room for '.tmp-…' / '.partial'
            raise InputError(f"{out}: folder name component {part[:40]!r}... is {len(part)} characters "
                             f"(at most 200)")
    try:
        if out.is_symlink():                 # commit beside the folder it points to, not over the link
            out = Path(os.path.realpath(out))
        exists, is_dir = out.exists(), out.is_dir()
    except OSError as exc:
        raise InputError(f"{out}: unusable output folder ({exc.strerror or exc})") from None
    if exists and not is_dir:
        raise InputError(f"{out}: exists and is not a folder")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{out}: {parent} is a file, not a folder")
            break
    return out


# --- atomic swap ---------------------------------------------------------------------

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_libc = None


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where unsupported."""
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            _libc.renameat2  # noqa: B018  (AttributeError where missing)
        except (OSError, AttributeError):
            _libc = False
    if not _libc:
        return False
    r = _libc.renameat2(_AT_FDCWD, os.fsencode(str(a)), _AT_FDCWD, os.fsencode(str(b)), _RENAME_EXCHANGE)
    if r == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(e, os.strerror(e), str(b))


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(str(d), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def exchange_or_replace(new: Path, target: Path) -> None:
    """Put folder ``new`` at ``target`` in one step; the old ``target`` (if any) is removed.

    With an existing target: an atomic exchange, then the old folder (now at
    ``new``) is deleted. Without ``renameat2``: ``target`` -> ``.<name>.old-<pid>``,
    ``new`` -> ``target``; :func:`recover` puts the old one back if a kill falls between.
    """
    new, target = Path(new), Path(target)
    if not target.exists() and not target.is_symlink():
        os.rename(new, target)
        _fsync_dir(target.parent)
        return
    if _renameat2_exchange(new, target):
        _fsync_dir(target.parent)
        shutil.rmtree(new, ignore_errors=True)
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    os.rename(target, old)
    os.rename(new, target)
    _fsync_dir(target.parent)
    shutil.rmtree(old, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover(out_dir) -> None:
    """Undo what a killed commit left beside ``out_dir`` (safe to call any time).

    ``.<name>.old-<pid>`` with no ``out_dir``: the old folder is put back. Stale
    ``.<name>.tmp-<pid>-*`` / ``.old-*`` folders of dead processes are removed.
    """
    out = Path(out_dir)
    parent = out.parent
    if not parent.is_dir():
        return
    for name in (out.name, out.name + PARTIAL_SUFFIX):
        for d in sorted(parent.glob(f".{name}.old-*")):
            pid = _pid_of(d.name.rsplit(".old-", 1)[-1])
            if pid is not None and pid != os.getpid() and _pid_alive(pid):
                continue
            target = parent / name
            if not target.exists():
                os.rename(d, target)
            else:
                shutil.rmtree(d, ignore_errors=True)
        for d in parent.glob(f".{name}.tmp-*"):
            pid = _pid_of(d.name.rsplit(".tmp-", 1)[-1].split("-")[0])
            if pid is not None and pid != os.getpid() and not _pid_alive(pid):
                shutil.rmtree(d, ignore_errors=True)


def _pid_of(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


# --- manifest ----------------------------------------------------------------------------

def _sha256(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(folder) -> dict | None:
    """The ``run.json`` of a run folder, or None where there is none (an older folder).

    Raises InputError naming the file when it is not a kneetrack run manifest.
    """
    p = Path(folder) / MANIFEST
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a valid run manifest ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT or not isinstance(doc.get("files"), dict):
        raise InputError(f"{p}: not a kneetrack run manifest (format {RUN_FORMAT!r})")
    return doc


def verify_folder(folder) -> dict | None:
    """Check a run folder against its manifest (every listed file present, same checksum).

    Returns the manifest (None for a folder without one). Raises InputError naming
    the first file that is missing or differs: the folder was edited or mixed.
    """
    doc = read_manifest(folder)
    if doc is None:
        return None
    for rel, digest in doc["files"].items():
        p = Path(folder) / rel
        if not p.is_file():
            raise InputError(f"{p}: listed in {MANIFEST} but missing (an incomplete run folder)")
        if digest and _sha256(p) != digest:
            raise InputError(f"{p}: differs from the file its run wrote ({MANIFEST}); the folder holds a mix")
    return doc


# --- the folder being written -------------------------------------------------------------

def _carry(src: Path, dst: Path, drop: set[str], rel: str = "") -> None:
    """Hard-link (or copy) everything under ``src`` into ``dst`` except the relative paths in ``drop``."""
    for entry in sorted(os.scandir(src), key=lambda e: e.name):
        r = f"{rel}{entry.name}"
        if r in drop or entry.name == MANIFEST and not rel:
            continue
        s, d = Path(entry.path), dst / entry.name
        if entry.is_symlink():
            os.symlink(os.readlink(s), d)
        elif entry.is_dir():
            d.mkdir(exist_ok=True)
            _carry(s, d, drop, r + "/")
            if not any(d.iterdir()) and any(x.startswith(r + "/") for x in drop):
                d.rmdir()               # e.g. step1/ of an old MbMBT run, all of it replaced
        else:
            try:
                os.link(s, d)
            except OSError:
                shutil.copy2(s, d)


class OutputFolder:
    """A run's output folder being written: a temporary sibling, committed as a whole.

    Parameters
    ----------
    out_dir : the final folder (``OUT``).

    Creating it checks the output path and makes the temporary folder (an
    InputError, one line, when it cannot be written); write files into
    :attr:`tmp`, then :meth:`commit` (or :meth:`commit_partial`); :meth:`discard`
    removes an uncommitted one (a kill leaves it for :func:`recover`).
    """

    def __init__(self, out_dir):
        self.out_dir = check_output_path(out_dir)
        recover(self.out_dir)
        parent = self.out_dir.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out_dir.name}.tmp-{os.getpid()}-", dir=parent))
        except OSError as exc:
            raise InputError(f"{self.out_dir}: cannot write the output folder ({exc.strerror or exc})") from None
        os.chmod(self.tmp, 0o777 & ~_umask())
        self.committed = False

    def _write_manifest(self, info: dict) -> None:
        files = {}
        for p in sorted(self.tmp.rglob("*")):
            if p.is_file() and not p.is_symlink():
                rel = p.relative_to(self.tmp).as_posix()
                if rel != MANIFEST and rel in self._own:
                    files[rel] = _sha256(p)
        doc = {"format": RUN_FORMAT, "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               **info, "files": files}
        p = self.tmp / MANIFEST
        with open(p, "w", encoding="utf-8") as fh:
            fh.write(json.dumps(doc, indent=1) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def commit(self, own: list[str], info: dict, *, carry_from_old: bool = True, drop_old: set[str] = frozenset(),
               target: Path | None = None) -> Path:
        """Finish the folder and swap it into place; returns the final path.

        ``own``: relative paths of the files this run wrote into :attr:`tmp`;
        ``info``: manifest fields (status, method, bones, instants, ...);
        ``carry_from_old``: keep the old folder's other files; ``drop_old``:
        relative paths of the old folder not to keep (besides ``own``);
        ``target``: where to commit (default ``OUT``).
        """
        target = Path(target) if target is not None else self.out_dir
        self._own = set(own)
        if carry_from_old and target.is_dir():
            _carry(target, self.tmp, set(own) | set(drop_old))
        self._write_manifest(info)            # every file was fsynced by its atomic write
        _fsync_dir(self.tmp)
        exchange_or_replace(self.tmp, target)
        self.committed = True
        return target

    def commit_partial(self, own: list[str], info: dict) -> Path:
        """Commit into ``OUT.partial`` (replacing an older partial folder); ``OUT`` is untouched."""
        return self.commit(own, {**info, "status": "partial"}, carry_from_old=False,
                           target=partial_dir(self.out_dir))

    def discard(self) -> None:
        """Remove the temporary folder (an uncommitted run)."""
        if not self.committed:
            shutil.rmtree(self.tmp, ignore_errors=True)


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m
