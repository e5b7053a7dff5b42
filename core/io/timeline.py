"""Trial timeline: the tracked instants of a multi-camera trial.

Per the trial format: the instants are the sorted union of all cameras' frame
times ``first_frame_time_s + n / frame_rate_hz`` on the trial's common clock
(n = the frame's index in the sequence, or, where a camera gives them, its frame
number: the number its file name carries, so missing frames keep their times),
times closer than ``merge_tol_s`` (1e-6 s) merged into one instant. A
synchronous biplane trial has one instant per frame; an interleaved one has
two instants per frame period, each imaged by one camera only.

A tracking run's ``timeline.csv`` (spec: ``index,time_s`` plus any columns the
application adds) is written by :func:`format_timeline_csv` and read back by
:func:`read_timeline_csv`: kneetrack's columns are ``score_<bone>``,
``seconds_<bone>``, then the confidence figures ``<figure>_<bone>``
(:data:`core.analysis.confidence.COLUMNS`, when the run computed them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError

__all__ = ["Timeline", "build_timeline", "format_timeline_csv", "read_timeline_csv"]


@dataclass
class Timeline:
    """Instants of a trial and which frame of each camera images them.

    Attributes
    ----------
    times_s : (N,) float64, instant times on the common clock, s, increasing.
    camera_frames : camera name -> (N,) int64, frame index (position in the
        camera's sequence) imaged at each instant, -1 where that camera did not
        image it. Dict order is the cameras' order in the trial.
    camera_frame_numbers : camera name -> (N,) int64, the frame *number* of that
        frame (from its file name where the camera uses them, else = the index),
        -1 where not imaged. Default: equal to ``camera_frames``.
    """

    times_s: np.ndarray
    camera_frames: dict[str, np.ndarray]
    camera_frame_numbers: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.times_s = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        self.camera_frames = {str(k): np.asarray(v, dtype=np.int64).reshape(-1)
                              for k, v in self.camera_frames.items()}
        for k, v in self.camera_frames.items():
            if len(v) != len(self.times_s):
                raise ValueError(f"timeline: camera {k!r} has {len(v)} entries, expected {len(self.times_s)}")
        nums = {str(k): np.asarray(v, dtype=np.int64).reshape(-1) for k, v in self.camera_frame_numbers.items()}
        for k, v in self.camera_frames.items():
            if k not in nums:
                nums[k] = v.copy()
            elif len(nums[k]) != len(v) or np.any((nums[k] < 0) != (v < 0)):
                raise ValueError(f"timeline: camera {k!r}: frame numbers do not match its frames")
        self.camera_frame_numbers = {k: nums[k] for k in self.camera_frames}

    @property
    def n_instants(self) -> int:
        """Number of instants N."""
        return int(len(self.times_s))

    def __len__(self) -> int:
        return self.n_instants

    @property
    def camera_names(self) -> list[str]:
        """Camera names in trial order."""
        return list(self.camera_frames)

    def cameras_at(self, i: int) -> list[str]:
        """Names of the cameras that imaged instant ``i`` (trial order)."""
        return [k for k, v in self.camera_frames.items() if v[i] >= 0]

    def frame_of(self, camera: str, i: int) -> int:
        """Frame index of ``camera`` at instant ``i``, -1 if it did not image it."""
        return int(self.camera_frames[camera][i])

    def instant_of(self, camera: str, frame: int) -> int:
        """Instant index at which ``camera`` took frame ``frame``."""
        hits = np.flatnonzero(self.camera_frames[camera] == int(frame))
        if len(hits) == 0:
            raise KeyError(f"camera {camera!r} has no frame {frame}")
        return int(hits[0])

    @property
    def n_cameras_per_instant(self) -> np.ndarray:
        """(N,) int, how many cameras imaged each instant."""
        if not self.camera_frames:
            return np.zeros(self.n_instants, dtype=np.int64)
        return np.sum([v >= 0 for v in self.camera_frames.values()], axis=0).astype(np.int64)

    @property
    def is_synchronous(self) -> bool:
        """True if every instant is imaged by every camera (single-plane trials too)."""
        return bool(self.camera_frames) and bool(np.all(self.n_cameras_per_instant == len(self.camera_frames)))

    @property
    def is_interleaved(self) -> bool:
        """True if there are >= 2 cameras and every instant is imaged by exactly one."""
        return len(self.camera_frames) >= 2 and self.n_instants > 0 \
            and bool(np.all(self.n_cameras_per_instant == 1))

    @property
    def kind(self) -> str:
        """'single-plane', 'synchronous', 'interleaved' or 'mixed'."""
        if len(self.camera_frames) == 1:
            return "single-plane"
        if self.is_synchronous:
            return "synchronous"
        if self.is_interleaved:
            return "interleaved"
        return "mixed"


def build_timeline(cameras, merge_tol_s: float = 1e-6) -> Timeline:
    """Build the timeline from the cameras' frame clocks.

    Parameters
    ----------
    cameras : list of (name, n_frames, frame_rate_hz, first_frame_time_s[, frame_numbers]);
        ``frame_numbers`` (n_frames,) strictly increasing ints (or None): frame i is
        at ``first_frame_time_s + frame_numbers[i] / frame_rate_hz`` instead of
        ``... + i / frame_rate_hz``.
    merge_tol_s : frame times closer than this (s) are one instant.

    Returns
    -------
    Timeline
        Instant time = the earliest frame time merged into it.

    Raises
    ------
    ValueError
        Duplicate names, negative frame count, frame rate <= 0 or non-finite,
        frame numbers of the wrong length or not increasing,
        or two frames of one camera merged into one instant.
    """
    names, times, owners, frames, numbers = [], [], [], [], []
    for c, cam in enumerate(cameras):
        name, n_frames, rate_hz, t0_s = cam[:4]
        nums = cam[4] if len(cam) > 4 else None
        name = str(name)
        if name in names:
            raise ValueError(f"timeline: duplicate camera name {name!r}")
        rate_hz, t0_s, n_frames = float(rate_hz), float(t0_s), int(n_frames)
        if not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"timeline: camera {name!r}: frame rate must be finite and > 0, got {rate_hz}")
        if not np.isfinite(t0_s):
            raise ValueError(f"timeline: camera {name!r}: first frame time must be finite, got {t0_s}")
        if n_frames < 0:
            raise ValueError(f"timeline: camera {name!r}: negative frame count {n_frames}")
        names.append(name)
        n = np.arange(n_frames)
        if nums is None:
            num = n
        else:
            num = np.asarray(nums, dtype=np.int64).reshape(-1)
            if len(num) != n_frames:
                raise ValueError(f"timeline: camera {name!r}: {len(num)} frame numbers for {n_frames} frames")
            if len(num) > 1 and not np.all(np.diff(num) > 0):
                raise ValueError(f"timeline: camera {name!r}: frame numbers must increase")
        times.append(t0_s + num / rate_hz)
        owners.append(np.full(n_frames, c))
        frames.append(n)
        numbers.append(num)
    if not names:
        return Timeline(np.zeros(0), {})
    t = np.concatenate(times)
    own = np.concatenate(owners)
    fr = np.concatenate(frames)
    num = np.concatenate(numbers)
    order = np.lexsort((own, t))
    t, own, fr, num = t[order], own[order], fr[order], num[order]
    # Cluster: a new instant starts where a time is > tol after the cluster's first time.
    inst = np.empty(len(t), dtype=np.int64)
    start_times = []
    k = -1
    for m in range(len(t)):
        if k < 0 or t[m] - start_times[k] > merge_tol_s:
            k += 1
            start_times.append(t[m])
        inst[m] = k
    N = k + 1
    cam_frames = {nm: np.full(N, -1, dtype=np.int64) for nm in names}
    cam_numbers = {nm: np.full(N, -1, dtype=np.int64) for nm in names}
    for c, nm in enumerate(names):
        sel = own == c
        idx = inst[sel]
        if len(np.unique(idx)) != len(idx):
            raise ValueError(f"timeline: camera {nm!r}: two frames closer than {merge_tol_s} s")
        cam_frames[nm][idx] = fr[sel]
        cam_numbers[nm][idx] = num[sel]
    return Timeline(np.array(start_times, dtype=np.float64), cam_frames, cam_numbers)


def _cell(v: float, digits: int) -> str:
    v = float(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.{digits}f}"


def format_timeline_csv(times_s: np.ndarray, columns: dict[str, np.ndarray], *,
                        digits: dict[str, int] | None = None) -> str:
    """The text of a ``timeline.csv``: ``index,time_s`` then ``columns`` in their order.

    Parameters
    ----------
    times_s : (N,) instant times, s.
    columns : column name -> (N,) float values (NaN -> ``NaN``, inf -> ``inf``).
    digits : column name -> decimals (default 6; names ending in ``seconds`` 4).
    """
    times_s = np.asarray(times_s, float).reshape(-1)
    names = list(columns)
    for k in names:
        if len(columns[k]) != len(times_s):
            raise ValueError(f"timeline.csv: column {k!r} has {len(columns[k])} values for {len(times_s)} instants")
    dig = {k: (digits or {}).get(k, 4 if k.startswith("seconds") else 6) for k in names}
    lines = [",".join(["index", "time_s"] + names)]
    for i, t in enumerate(times_s):
        lines.append(",".join([str(i), f"{t:.6f}"] + [_cell(columns[k][i], dig[k]) for k in names]))
    return "\n".join(lines) + "\n"


def read_timeline_csv(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(times_s (N,), column name -> (N,) float)`` of a ``timeline.csv`` (``index,time_s`` first).

    Raises InputError naming the file when the header lacks ``index,time_s`` or a row is malformed.
    """
    p = Path(path)
    try:
        rows = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except FileNotFoundError:
        raise InputError(f"{p}: timeline.csv not found") from None
    if not rows:
        raise InputError(f"{p}: empty timeline.csv")
    head = [h.strip() for h in rows[0].split(",")]
    if head[:2] != ["index", "time_s"]:
        raise InputError(f"{p}: timeline.csv must start with the columns index,time_s (got {','.join(head[:2])})")
    data = []
    for n, ln in enumerate(rows[1:], start=2):
        cells = ln.split(",")
        if len(cells) != len(head):
            raise InputError(f"{p}: line {n}: {len(cells)} values for {len(head)} columns")
        try:
            data.append([float(c) for c in cells])
        except ValueError:
            raise InputError(f"{p}: line {n}: not a number in {ln.strip()!r}") from None
    a = np.array(data, float).reshape(-1, len(head))
    return a[:, 1].copy(), {h: a[:, j].copy() for j, h in enumerate(head) if j >= 2}
