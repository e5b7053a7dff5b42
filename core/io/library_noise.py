"""C-library noise (OpenCV, FFmpeg, ITK / MetaImage, libpng, libtiff) kept off the user's terminal.

Those libraries write their own lines straight to file descriptor 2 (``std::cerr`` /
``fprintf(stderr)``), before the exception or the failed status that our readers turn into
one :class:`core.errors.InputError` line. :func:`captured_stderr` redirects descriptor 2
into a temporary file around such a call: when the call succeeds the lines are dropped
(silenced); when it fails the reader folds them into its one line (:func:`reason`).

Descriptor 2 is process-wide: a lock serialises the captures, and only readers use it (the
run's progress and messages are written outside any capture).
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import threading

__all__ = ["captured_stderr", "reason"]

_lock = threading.RLock()


class _Noise:
    """What the libraries wrote while captured (``text``; empty until the block ends)."""

    text: str = ""

    def one_line(self, limit: int = 160) -> str:
        return reason(self.text, limit=limit)


@contextlib.contextmanager
def captured_stderr():
    """Redirect file descriptor 2 into a temporary file for the block; yields a :class:`_Noise`."""
    box = _Noise()
    with _lock:
        try:
            saved = os.dup(2)
        except OSError:                   # no descriptor 2 (a detached process): nothing to capture
            yield box
            return
        try:
            tmp = tempfile.TemporaryFile()
        except OSError:
            os.close(saved)
            yield box
            return
        try:
            try:
                sys.stderr.flush()
            except (AttributeError, ValueError, OSError):
                pass
            os.dup2(tmp.fileno(), 2)
            try:
                yield box
            finally:
                try:
                    sys.stderr.flush()
                except (AttributeError, ValueError, OSError):
                    pass
                os.dup2(saved, 2)
                tmp.seek(0)
                box.text = tmp.read(65536).decode("utf-8", errors="replace")
        finally:
            os.close(saved)
            tmp.close()


_POINTER = re.compile(r"\(0x[0-9a-fA-F]+\)")
_SOURCE = re.compile(r"\S+\.(?:cxx|cpp|cc|h|hxx):\d+:?")


def reason(text: str, *, limit: int = 160) -> str:
    """Library output (several lines, source paths, object addresses) as one short line."""
    lines = []
    for ln in str(text).splitlines():
        ln = _SOURCE.sub("", _POINTER.sub("", ln)).strip(" :\t")
        if not ln or ln.startswith("Exception thrown in SimpleITK") or ln.startswith("Reason: No such file"):
            continue
        ln = re.sub(r"^ITK ERROR:\s*", "", ln)
        if ln not in lines:
            lines.append(ln)
    out = "; ".join(re.sub(r"\s+", " ", ln) for ln in lines)
    out = "".join(ch if ch.isprintable() and ch != "\ufffd" else "?" for ch in out)
    return out if len(out) <= limit else out[:limit - 3] + "..."
