"""Session files and the autosave journal (Qt-free).

Session file (``*.kneetrack-session.json``, readable JSON)::

    {"format": "kneetrack-session/1", "trial": "/abs/path/trial.toml",
     "saved_utc": "...", "state": {current_index, active_bone, keyframes,
     flagged, steps, view, bones: {name: {T_world_from_model_rowmajor: [16 | null per
     instant], status: [...], score: [...]}}}}

Written atomically; an existing file is replaced only when the caller says so
(the GUI asks first).

Autosave journal (JSON lines, append-only, each line flushed and fsync'd):
line 1 is a header ``{"op": "open", "trial": ..., "session": ... | null, "init": INIT_DIR | null}``;
each following line is one :class:`app.state.SessionState` record (final
values, e.g. ``{"op": "pose", "bone", "index", "T", "status", "score"}``).
The current instant (``{"op": "current", "index"}``) and each camera's display settings
(``{"op": "display", "camera", "settings"}``) are recorded too, flushed but not fsync'd, and only
once an edit has started the journal. A crash or kill therefore loses at most the record being written; a torn last
line is ignored on replay. Saving the session starts a fresh journal; a clean
close deletes it. On reopening the same trial, a journal with records offers
recovery: the header's session (if any) is loaded, then the records replayed.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from app.state import SessionState
from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["SESSION_FORMAT", "LIGHT_OPS", "edit_records", "save_session", "read_session", "apply_session", "Journal",
           "journal_path_for", "default_journal_dir", "read_journal"]

SESSION_FORMAT = "kneetrack-session/1"
#: journal records that are not edits (current instant, display settings): replayed, never counted as changes
LIGHT_OPS = ("current", "display")


def edit_records(recs: list[dict]) -> list[dict]:
    """The records of a journal that are edits (poses, flags, keyframes)."""
    return [r for r in recs if r.get("op") not in LIGHT_OPS]


def save_session(path, state: SessionState, *, overwrite: bool = False) -> Path:
    """Write the session (atomic). Raises OutputExistsError unless ``overwrite``."""
    p = Path(path)
    doc = {
        "format": SESSION_FORMAT,
        "trial": state.trial_path,
        "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "state": state.to_dict(),
    }
    atomic_write_text(p, json.dumps(doc, indent=1) + "\n", overwrite=overwrite)
    return p


def read_session(path) -> dict:
    """Read and check a session file -> its dict (InputError on a bad file)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: session file not found")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not a kneetrack session (bad JSON: {exc.msg if hasattr(exc, 'msg') else exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SESSION_FORMAT:
        raise InputError(f"{p}: not a kneetrack session (format must be {SESSION_FORMAT!r})")
    if not doc.get("trial"):
        raise InputError(f"{p}: session names no trial")
    tp = Path(doc["trial"])
    if not tp.is_absolute():
        tp = (p.parent / tp).resolve()
    doc["trial"] = str(tp)
    return doc


def apply_session(state: SessionState, doc: dict) -> None:
    """Restore a session dict onto a state opened on the same trial."""
    state.load_dict(doc["state"])
    state.dirty = False


def default_journal_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "kneetrack" / "journals"


def journal_path_for(trial_path, journal_dir=None) -> Path:
    """Journal file of a trial (one per trial, keyed by its absolute path)."""
    d = Path(journal_dir) if journal_dir is not None else default_journal_dir()
    key = hashlib.sha1(str(Path(trial_path).resolve()).encode()).hexdigest()[:16]
    return d / f"{Path(trial_path).parent.name or 'trial'}-{key}.jsonl"


def read_journal(path) -> tuple[dict | None, list[dict]]:
    """(header, records) of a journal; a torn or corrupt line ends the replay."""
    p = Path(path)
    if not p.is_file():
        return None, []
    header, recs = None, []
    with open(p, "r", encoding="utf-8", errors="replace") as fh:
        for k, line in enumerate(fh):
            if not line.endswith("\n"):
                break  # torn last line (killed mid-write)
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break
            if k == 0:
                if rec.get("op") != "open":
                    return None, []
                header = rec
            else:
                recs.append(rec)
    return header, recs


class Journal:
    """Append-only autosave journal attached to a state's ``recorded`` event."""

    def __init__(self, path, state: SessionState, *, session_path=None, sync=None):
        self.path = Path(path)
        self.sync = sync               # callable(fd): fsync off the GUI thread (None: here, now)
        self.state = state
        self.session_path = None if session_path is None else str(session_path)
        self._fh = None
        self.n_records = 0
        self.paused = False
        self._light: dict = {}
        state.recorded.connect(self._on_record)

    def _open(self):
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w", encoding="utf-8")
            self._write({"op": "open", "trial": self.state.trial_path, "session": self.session_path,
                         "init": getattr(self.state, "init_dir", None),
                         "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        return self._fh

    def _write(self, rec: dict, *, durable: bool = True) -> None:
        fh = self._fh
        fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
        fh.flush()                     # in the kernel now: survives a crash or kill -9 of the GUI
        if durable:
            if self.sync is not None:
                self.sync(fh.fileno())  # fsync in a background thread (app.workers.BackgroundFsync)
            else:
                os.fsync(fh.fileno())

    def _on_record(self, rec: dict) -> None:
        if self.paused:
            return
        if rec.get("op") in LIGHT_OPS:
            # the current instant and display settings: kept, but they alone start no journal (nothing to
            # recover) and are not fsync'd (a scrub must not wait for the disk)
            self._light[(rec["op"], rec.get("camera"))] = rec
            if self._fh is not None:
                self._write(rec, durable=False)
            return
        fresh = self._fh is None
        self._open()
        if fresh:
            for r in self._light.values():
                self._write(r, durable=False)
        self._write(rec)
        self.n_records += 1

    def restart(self, session_path=None) -> None:
        """After a save: a fresh journal based on the saved session."""
        self.close_file()
        self.session_path = None if session_path is None else str(session_path)
        self.path.unlink(missing_ok=True)
        self.n_records = 0

    def close_file(self) -> None:
        if self._fh is not None:
            if self.sync is not None and hasattr(self.sync, "flush"):
                self.sync.flush()          # the pending background fsync is done before the file closes
            self._fh.close()
            self._fh = None

    def discard(self) -> None:
        """Clean close: stop listening and delete the journal."""
        self.state.recorded.disconnect(self._on_record)
        self.close_file()
        self.path.unlink(missing_ok=True)

    def detach(self) -> None:
        """Stop listening but keep the file (e.g. a test simulating a crash)."""
        self.state.recorded.disconnect(self._on_record)
        self.close_file()
