"""Instants worth a second look after tracking: score drops and pose jumps.

A tracked sequence is smooth: the similarity score varies slowly and the
bones move continuously. An instant whose score falls well below its
neighbours', or whose pose leaves the path through its neighbours, is where a
registration most likely slipped into a wrong optimum. Both tests are robust
(median / MAD over the trial), so one bad instant does not hide another.

* **score drop**: ``median(window) - score > max(min_score_drop,
  k * 1.4826 * MAD)`` of the score's deviations from its running median.
* **pose jump**: the distance of the bone's pose from the midpoint of its two
  neighbours (translation of the bone's centre in mm, rotation in deg),
  above ``max(min_jump, k * 1.4826 * MAD)`` of that distance over the trial
  and not below the neighbours' own distances (one wrong instant also bends
  the path at its neighbours, by half as much). Instants whose neighbours are
  missing are not tested.
* **low confidence** (when the run's confidence figures are given,
  :mod:`core.analysis.confidence`): an ambiguous optimum (another pose along a
  viewing ray scores within the margin), or an uncertainty along a ray above
  ``max_sigma_ray_mm`` (several views; ``max_sigma_depth_single_mm`` where one
  view sees the bone) or about a rotation axis above ``max_sigma_rot_deg``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from core.analysis.confidence import flag_reasons
from core.geometry import transforms as tf

__all__ = ["ReviewConfig", "Suspect", "suspect_instants"]


@dataclass(frozen=True)
class ReviewConfig:
    """Thresholds of :func:`suspect_instants`.

    window : running-median length of the score test (instants, odd).
    k : robust z threshold (multiples of 1.4826 * MAD) for both tests.
    min_score_drop : smallest score drop reported (score units, GC 0..1).
    min_jump_mm, min_jump_deg : smallest pose jump reported.
    max_sigma_ray_mm, max_sigma_rot_deg : confidence test: the largest acceptable
        uncertainty along a viewing ray where several views see the bone (mm) / about a
        rotation axis (deg) (:func:`core.analysis.confidence.flag_reasons`).
    max_sigma_depth_single_mm : the same along the ray of an instant one view sees.
        Chosen on the 10-frame phantoms (benchmarks/bench_wrist.py --phantom --phantom-frames 10:
        biplane: 6 of 6 bone-instants with mTRE > 1.5 mm flagged, 0 of 34 others; single plane:
        19 of 23, 2 of 17; rotation 2.0 deg flagged 6 of 34 good biplane ones) and checked on the
        30-frame ones (the closing note of issue 15 gives the figures).
    """

    window: int = 7
    k: float = 5.0
    min_score_drop: float = 0.03
    min_jump_mm: float = 1.0
    min_jump_deg: float = 1.5
    max_sigma_ray_mm: float = 2.0
    max_sigma_rot_deg: float = 3.0
    max_sigma_depth_single_mm: float = 6.0

    def confidence_reasons(self, values) -> list[str]:
        """:func:`core.analysis.confidence.flag_reasons` with these thresholds."""
        return flag_reasons(values, max_sigma_ray_mm=self.max_sigma_ray_mm, max_sigma_rot_deg=self.max_sigma_rot_deg,
                            max_sigma_depth_single_mm=self.max_sigma_depth_single_mm)


@dataclass(frozen=True)
class Suspect:
    """One instant to review: ``index``, ``bone`` and a short human ``reason``."""

    index: int
    bone: str
    reason: str


def _robust_threshold(x: np.ndarray, k: float, floor: float) -> float:
    x = x[np.isfinite(x)]
    if len(x) < 3:
        return float("inf")
    mad = float(np.median(np.abs(x - np.median(x))))
    return max(floor, k * 1.4826 * mad)


def _score_drops(score: np.ndarray, cfg: ReviewConfig) -> np.ndarray:
    """(N,) drop below the running median (NaN where the score is missing)."""
    s = np.asarray(score, float)
    ok = np.isfinite(s)
    drop = np.full(len(s), np.nan)
    if ok.sum() < 3:
        return drop
    vals = s[ok]
    w = max(3, int(cfg.window) | 1)
    med = median_filter(vals, size=min(w, len(vals) | 1), mode="nearest")
    drop[ok] = med - vals
    return drop


def _pose_jumps(T: np.ndarray, centre_model_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) mm and deg: pose i against the midpoint of poses i-1 and i+1 (NaN at gaps)."""
    n = len(T)
    jm, jd = np.full(n, np.nan), np.full(n, np.nan)
    ok = np.all(np.isfinite(T.reshape(n, 16)), axis=1)
    c = np.array([tf.apply(T[i], centre_model_mm) if ok[i] else np.full(3, np.nan) for i in range(n)])
    for i in range(1, n - 1):
        if not (ok[i - 1] and ok[i] and ok[i + 1]):
            continue
        jm[i] = float(np.linalg.norm(c[i] - 0.5 * (c[i - 1] + c[i + 1])))
        # rotation: half of the step from i-1 to i+1, compared with where i is
        D = T[i + 1][:3, :3] @ T[i - 1][:3, :3].T
        half = tf.rotation_from_rotvec_rad(0.5 * Rotation.from_matrix(D).as_rotvec())
        mid = half @ T[i - 1][:3, :3]
        jd[i] = tf.rotation_angle_deg(T[i][:3, :3] @ mid.T)
    return jm, jd


def _local_max(x: np.ndarray, i: int) -> bool:
    """x[i] is finite and not below its finite neighbours (a wrong instant i also bends i-1 and i+1)."""
    if not np.isfinite(x[i]):
        return False
    return all(not (0 <= j < len(x)) or not np.isfinite(x[j]) or x[i] >= x[j] for j in (i - 1, i + 1))


def suspect_instants(scores: dict, poses: dict, centres_model_mm: dict | None = None,
                     config: ReviewConfig | None = None, confidence: dict | None = None) -> list[Suspect]:
    """Instants to review, sorted by index.

    Parameters
    ----------
    scores : bone -> (N,) similarity per instant (NaN = none).
    poses : bone -> (N, 4, 4) ``T_world_from_<bone>`` (NaN rows = none).
    centres_model_mm : bone -> (3,) point whose motion is tested (default:
        the model origin).
    config : thresholds (:class:`ReviewConfig`).
    confidence : optional bone -> column name -> (N,) confidence figures
        (:func:`core.analysis.confidence.confidence_arrays`, or the ``timeline.csv``
        columns; NaN = not computed).

    Returns
    -------
    list of :class:`Suspect`, one per (instant, bone) that fails a test.
    """
    cfg = config or ReviewConfig()
    out: list[Suspect] = []
    confidence = confidence or {}
    for bone in sorted(set(scores) | set(poses) | set(confidence)):
        reasons: dict[int, list[str]] = {}
        cols = confidence.get(bone)
        if cols:
            n = len(next(iter(cols.values())))
            for i in range(n):
                for r in cfg.confidence_reasons({c: cols[c][i] for c in cols}):
                    reasons.setdefault(i, []).append(r)
        if bone in scores:
            drop = _score_drops(scores[bone], cfg)
            thr = _robust_threshold(drop, cfg.k, cfg.min_score_drop)
            for i in np.flatnonzero(np.nan_to_num(drop, nan=-np.inf) > thr):
                reasons.setdefault(int(i), []).append(f"score {drop[i]:.3f} below its neighbours")
        if bone in poses:
            T = np.asarray(poses[bone], float).reshape(-1, 4, 4)
            c = np.zeros(3) if not centres_model_mm or bone not in centres_model_mm else \
                np.asarray(centres_model_mm[bone], float)
            jm, jd = _pose_jumps(T, c)
            tm = _robust_threshold(jm, cfg.k, cfg.min_jump_mm)
            td = _robust_threshold(jd, cfg.k, cfg.min_jump_deg)
            for i in range(len(T)):
                if _local_max(jm, i) and jm[i] > tm:
                    reasons.setdefault(i, []).append(f"jumps {jm[i]:.1f} mm off its neighbours' path")
                if _local_max(jd, i) and jd[i] > td:
                    reasons.setdefault(i, []).append(f"turns {jd[i]:.1f} deg off its neighbours' path")
        out += [Suspect(i, bone, "; ".join(r)) for i, r in reasons.items()]
    return sorted(out, key=lambda s: (s.index, s.bone))
