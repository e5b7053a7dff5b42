"""Accuracy of tracked poses and kinematics against a reference.

Metrics (papers 000 §2.4 and 001):

* **mTRE** of a bone at an instant: mean distance, over points spread on the
  bone's surface, between the points placed by the estimated and by the true
  pose ``T_world_from_model``; **mmTRE** its mean over the instants, **peak**
  its maximum, **success** ``mTRE < 1.5 mm``.
* **Per-DOF camera-frame errors**: the bone centre's displacement
  ``c_est - c_true`` in camera axes (x, y in-plane; z out-of-plane, along the
  optical axis), and the rotation error ``R_err = R_est @ R_true.T`` (world
  axes; the rotation that takes the true orientation to the estimated one) as
  a rotation vector expressed in camera axes, ``R_cam_from_world @ rotvec``,
  in degrees (components about camera x, y, z).
* **Agreement** of a series ``est`` with a reference ``ref``, differences
  ``d = est - ref``: MAD = mean |d|, bias = mean d, precision = SD of d
  (ddof=1), and R² = squared Pearson correlation of est and ref (the
  coefficient of determination of the least-squares line of est on ref, as a
  regression in MATLAB reports it; insensitive to bias and scale). ``R2_identity``
  = 1 - Σd² / Σ(ref - mean ref)² (agreement with the identity line) is also given.
* **Wilcoxon signed-rank test** between two methods' per-trial errors.
* **Like with like** (:func:`evaluate_output`): the tracking error of the
  tibiofemoral kinematics is computed with *one* pair of anatomical frames for
  the estimate and the truth (the trial's automatic ACS, applied to both pose
  series), so it holds only the tracking error; the difference between those
  frames and the truth's own (``truth/shape.toml`` [anatomical_frames], where the
  truth has them) is reported separately, as angles / mm between the frames and
  as the kinematics change it causes on the true poses.

All functions ignore instants where either side is NaN (no pose).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.kinematics_csv import read_kinematics_csv

__all__ = [
    "surface_points_model_mm", "mtre_mm", "summary_tre", "pose_errors_camera", "DOF_COMPONENTS",
    "error_stats", "agreement", "agreement_table", "aggregate_tables", "format_table",
    "wilcoxon_compare", "compare_methods", "evaluate_poses",
    "evaluate_output", "format_evaluation", "to_jsonable", "dumps_json",
    "kinematics_same_frames", "acs_difference", "read_truth_frames",
]

#: Keys of :func:`pose_errors_camera` summarised per bone.
DOF_COMPONENTS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")



# --- surface points and mTRE ------------------------------------------------------

def surface_points_model_mm(mesh, n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points spread uniformly (by area) over a bone surface, model frame.

    Parameters
    ----------
    mesh : ``trimesh.Trimesh`` (model frame, mm), or a (V, 3) vertex array
        (then a random subset of ``n`` vertices, or all if fewer).
    n : number of points.
    seed : random seed (deterministic).

    Returns
    -------
    pts_model_mm : (n, 3) float64 (fewer only for a vertex array with < n vertices).
    """
    if hasattr(mesh, "faces") and len(getattr(mesh, "faces", [])) > 0:
        import trimesh
        pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=int(seed))
        return np.asarray(pts, dtype=float)
    V = np.asarray(getattr(mesh, "vertices", mesh), dtype=float).reshape(-1, 3)
    if len(V) == 0:
        raise ValueError("surface_points_model_mm: empty mesh")
    if len(V) <= n:
        return V.copy()
    idx = np.random.default_rng(seed).choice(len(V), size=int(n), replace=False)
    return V[np.sort(idx)]


def _poses(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape == (4, 4):
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"expected (N, 4, 4) poses, got shape {T.shape}")
    return T


def _valid(*Ts) -> np.ndarray:
    ok = np.ones(len(Ts[0]), dtype=bool)
    for T in Ts:
        ok &= np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    return ok


def mtre_mm(T_est, T_true, pts_model_mm) -> np.ndarray:
    """Mean target registration error per instant.

    Parameters
    ----------
    T_est, T_true : (N, 4, 4) or (4, 4) poses ``T_world_from_model``; NaN = no pose.
    pts_model_mm : (M, 3) surface points in the model frame, mm.

    Returns
    -------
    mtre : (N,) mm, mean over the points of ``|T_est p - T_true p|``; NaN where
        either pose is missing.
    """
    A, B = _poses(T_est), _poses(T_true)
    if len(A) != len(B):
        raise ValueError(f"mtre_mm: {len(A)} estimated poses vs {len(B)} true poses")
    P = np.asarray(pts_model_mm, dtype=float).reshape(-1, 3)
    ok = _valid(A, B)
    out = np.full(len(A), np.nan)
    idx = np.flatnonzero(ok)
    step = max(1, 2_000_000 // max(1, len(P)))  # bound memory to ~2e6 points per block
    for s in range(0, len(idx), step):
        k = idx[s:s + step]
        D = A[k] - B[k]
        d = P[None] @ np.transpose(D[:, :3, :3], (0, 2, 1)) + D[:, None, :3, 3]
        out[k] = np.linalg.norm(d, axis=2).mean(axis=1)
    return out


def summary_tre(mtre, success_mm: float = 1.5) -> dict:
    """Summary of an mTRE series (NaN instants ignored).

    Returns
    -------
    dict with ``mmTRE`` (mean, mm), ``peak`` (max, mm), ``success_rate``
    (fraction of evaluated instants with mTRE < ``success_mm``), ``n``
    (instants evaluated), ``success_mm``. NaN values when ``n == 0``.
    """
    m = np.asarray(mtre, dtype=float).reshape(-1)
    m = m[np.isfinite(m)]
    if len(m) == 0:
        return {"mmTRE": math.nan, "peak": math.nan, "success_rate": math.nan, "n": 0,
                "success_mm": float(success_mm)}
    return {"mmTRE": float(m.mean()), "peak": float(m.max()),
            "success_rate": float(np.mean(m < success_mm)), "n": int(len(m)),
            "success_mm": float(success_mm)}


# --- per-DOF errors in camera axes ---------------------------------------------------

def pose_errors_camera(T_est, T_true, camera, centre_model_mm) -> dict:
    """Per-DOF pose errors per instant, expressed in a camera's axes.

    Parameters
    ----------
    T_est, T_true : (N, 4, 4) or (4, 4) ``T_world_from_model``; NaN = no pose.
    camera : :class:`core.geometry.camera.Camera` (uses ``R``, ``t_mm``: ``x_cam = R X + t``).
    centre_model_mm : (3,) bone centre in the model frame (e.g. mesh centroid).

    Returns
    -------
    dict of (N,) arrays (NaN where either pose is missing):
        ``x_mm``, ``y_mm`` (in-plane), ``z_mm`` (out-of-plane, along the optical
        axis): ``c_est - c_true`` of the centre in camera axes;
        ``rx_deg``, ``ry_deg``, ``rz_deg``: rotation vector of
        ``R_est @ R_true.T`` in camera axes, degrees;
        ``in_plane_mm`` = hypot(x, y); ``translation_mm`` = |c_est - c_true|;
        ``rotation_deg`` = angle of the rotation error.
    """
    from scipy.spatial.transform import Rotation

    A, B = _poses(T_est), _poses(T_true)
    if len(A) != len(B):
        raise ValueError(f"pose_errors_camera: {len(A)} estimated poses vs {len(B)} true poses")
    c = np.asarray(centre_model_mm, dtype=float).reshape(3)
    Rc = np.asarray(camera.R, dtype=float)
    N = len(A)
    dt = np.full((N, 3), np.nan)
    rv = np.full((N, 3), np.nan)
    ok = _valid(A, B)
    if np.any(ok):
        a, b = A[ok], B[ok]
        ce = a[:, :3, :3] @ c + a[:, :3, 3]
        ct = b[:, :3, :3] @ c + b[:, :3, 3]
        dt[ok] = (ce - ct) @ Rc.T
        R_err = a[:, :3, :3] @ np.transpose(b[:, :3, :3], (0, 2, 1))
        rv_world = Rotation.from_matrix(R_err).as_rotvec()
        rv[ok] = np.rad2deg(rv_world @ Rc.T)
    return {"x_mm": dt[:, 0], "y_mm": dt[:, 1], "z_mm": dt[:, 2],
            "rx_deg": rv[:, 0], "ry_deg": rv[:, 1], "rz_deg": rv[:, 2],
            "in_plane_mm": np.hypot(dt[:, 0], dt[:, 1]), "translation_mm": np.linalg.norm(dt, axis=1),
            "rotation_deg": np.linalg.norm(rv, axis=1)}


# --- agreement statistics ----------------------------------------------------------

def error_stats(d) -> dict:
    """MAD (mean |d|), bias (mean d), precision (SD of d, ddof=1) and n of a difference series (NaN ignored)."""
    d = np.asarray(d, dtype=float).reshape(-1)
    d = d[np.isfinite(d)]
    n = int(len(d))
    return {"MAD": float(np.mean(np.abs(d))) if n else math.nan,
            "bias": float(np.mean(d)) if n else math.nan,
            "precision": float(np.std(d, ddof=1)) if n >= 2 else math.nan,
            "n": n}


def _finite_pairs(a, b, who: str) -> tuple[np.ndarray, np.ndarray]:
    """Flatten two paired series and keep the pairs where both are finite."""
    a = np.asarray(a, dtype=float).reshape(-1)
    b = np.asarray(b, dtype=float).reshape(-1)
    if len(a) != len(b):
        raise ValueError(f"{who}: {len(a)} vs {len(b)} values (must be paired)")
    ok = np.isfinite(a) & np.isfinite(b)
    return a[ok], b[ok]


def agreement(est, ref) -> dict:
    """Agreement of a 1-D series with its reference (pairs with a NaN ignored).

    Parameters
    ----------
    est, ref : (N,) same units (e.g. ``flexion_deg``).

    Returns
    -------
    dict: ``MAD``, ``bias``, ``precision`` of ``d = est - ref`` (see
    :func:`error_stats`); ``R2`` = squared Pearson correlation of est and ref;
    ``R2_identity`` = 1 - Σd²/Σ(ref - mean)²; ``n`` pairs. R² values are NaN
    when fewer than 2 pairs or a series is constant.
    """
    e, r = _finite_pairs(est, ref, "agreement")
    out = error_stats(e - r)
    r2 = r2i = math.nan
    if len(e) >= 2:
        se, sr = e - e.mean(), r - r.mean()
        den = math.sqrt(float(np.sum(se ** 2)) * float(np.sum(sr ** 2)))
        if den > 0:
            r2 = min(1.0, (float(np.sum(se * sr)) / den) ** 2)
        sst = float(np.sum(sr ** 2))
        if sst > 0:
            r2i = 1.0 - float(np.sum((e - r) ** 2)) / sst
    out["R2"] = r2
    out["R2_identity"] = r2i
    return out


def agreement_table(est: dict, ref: dict) -> dict:
    """:func:`agreement` per component (keys of ``est`` that ``ref`` also has, in ``est``'s order)."""
    names = [k for k in est if k in ref]
    if not names:
        raise ValueError("agreement_table: no component common to the estimate and the reference")
    return {k: agreement(est[k], ref[k]) for k in names}


def aggregate_tables(tables: list) -> dict:
    """Mean and SD (ddof=1) across trials of each metric of several agreement tables.

    Returns ``{component: {metric: (mean, sd)}}`` as the paper's Tables 1-3
    report them (NaN trials ignored per metric); renders with :func:`format_table`.
    """
    if not tables:
        raise ValueError("aggregate_tables: no tables")
    out = {}
    for comp in tables[0]:
        out[comp] = {}
        for metric in tables[0][comp]:
            v = np.array([t[comp][metric] for t in tables if comp in t], dtype=float)
            v = v[np.isfinite(v)]
            if metric == "n":
                out[comp][metric] = (float(v.sum()) if len(v) else 0.0, math.nan)
                continue
            out[comp][metric] = (float(v.mean()) if len(v) else math.nan,
                                 float(v.std(ddof=1)) if len(v) >= 2 else math.nan)
    return out


def _fmt(v, digits: int) -> str:
    if isinstance(v, tuple):
        m, s = v
        return f"{_fmt(m, digits)} ± {_fmt(s, digits)}" if np.isfinite(s) else _fmt(m, digits)
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    s = f"{v:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s  # no "-0.00"


def format_table(table: dict, *, title: str | None = None, digits: int = 2,
                 columns=("MAD", "bias", "precision", "R2", "n"), first: str = "component") -> str:
    """Plain-text table: one row per component, columns MAD, bias, precision, R², n.

    ``table`` is ``{component: {metric: value}}`` as :func:`agreement_table` or
    :func:`aggregate_tables` give it (``(mean, sd)`` cells print as ``m ± s``);
    metrics a table lacks print as ``-``. Units are those in the component names.
    """
    heads = {"R2": "R²", "R2_identity": "R²(identity)"}
    rows = [[first] + [heads.get(c, c) for c in columns]]
    for comp, m in table.items():
        rows.append([comp] + [_fmt(m.get(c), digits) if c != "R2" else _fmt(m.get(c), max(digits, 2) + 1)
                              for c in columns])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    if title:
        lines.append(title)
    for j, r in enumerate(rows):
        lines.append("  ".join(r[0].ljust(widths[0]) if i == 0 else r[i].rjust(widths[i])
                               for i in range(len(r))).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def wilcoxon_compare(errors_a, errors_b) -> dict:
    """Wilcoxon signed-rank test of paired per-trial errors (``scipy.stats.wilcoxon``).

    Parameters
    ----------
    errors_a, errors_b : (K,) one value per trial for methods A and B (pairs with NaN dropped).

    Returns
    -------
    dict: ``statistic``, ``p_value`` (two-sided), ``n`` pairs, ``median_diff``
    (median of a - b). All differences zero gives statistic 0, p 1; fewer than
    one non-zero pair gives NaN.
    """
    from scipy import stats

    a, b = _finite_pairs(errors_a, errors_b, "wilcoxon_compare")
    n = int(len(a))
    med = float(np.median(a - b)) if n else math.nan
    if n == 0:
        return {"statistic": math.nan, "p_value": math.nan, "n": 0, "median_diff": med}
    if np.all(a - b == 0):
        return {"statistic": 0.0, "p_value": 1.0, "n": n, "median_diff": 0.0}
    res = stats.wilcoxon(a, b)
    return {"statistic": float(res.statistic), "p_value": float(res.pvalue), "n": n, "median_diff": med}


def compare_methods(tables_a: list, tables_b: list, metric: str = "precision") -> dict:
    """Wilcoxon test per component of one metric across trials (e.g. SbMBT vs MbMBT).

    Parameters
    ----------
    tables_a, tables_b : per-trial agreement tables (:func:`agreement_table`) of
        methods A and B, paired by position (same trials, same order).
    metric : ``'MAD'``, ``'bias'``, ``'precision'`` or ``'R2'``; ``'bias'`` is
        compared as ``|bias|``.

    Returns
    -------
    ``{component: wilcoxon_compare(a, b) plus mean_a, mean_b}``.
    """
    if len(tables_a) != len(tables_b):
        raise ValueError(f"compare_methods: {len(tables_a)} vs {len(tables_b)} trials (must be paired)")
    out = {}
    for comp in (tables_a[0] if tables_a else {}):
        a = np.array([t[comp][metric] for t in tables_a], dtype=float)
        b = np.array([t[comp][metric] for t in tables_b], dtype=float)
        if metric == "bias":
            a, b = np.abs(a), np.abs(b)
        r = wilcoxon_compare(a, b)
        r["mean_a"], r["mean_b"] = float(np.nanmean(a)), float(np.nanmean(b))
        out[comp] = r
    return out


# --- kinematics in the same frames; ACS differences ------------------------------------

def kinematics_same_frames(est: dict, truth: dict, T_femur_from_facs, T_tibia_from_tacs, side: str) -> dict:
    """Agreement of estimated and true tibiofemoral kinematics, both computed in one pair of ACS.

    Parameters
    ----------
    est, truth : ``{'femur': (N, 4, 4), 'tibia': (N, 4, 4)}`` ``T_world_from_model`` (NaN = no pose).
    T_femur_from_facs, T_tibia_from_tacs : (4, 4) anatomical frames in the model frames
        (e.g. the trial's automatic ACS), applied to both series.
    side : 'right' | 'left'.

    Returns
    -------
    :func:`agreement_table` of the six Grood-Suntay components (``flexion_deg`` ...
    ``medial_mm``): estimate minus truth, so it holds the tracking error only (planting
    the truth as the estimate gives 0 whatever the frames).
    """
    from core.knee.kinematics import JC_NAMES, grood_suntay

    je = grood_suntay(est["femur"], est["tibia"], T_femur_from_facs, T_tibia_from_tacs, side).as_array()
    jt = grood_suntay(truth["femur"], truth["tibia"], T_femur_from_facs, T_tibia_from_tacs, side).as_array()
    je, jt = np.atleast_2d(je), np.atleast_2d(jt)
    return agreement_table({k: je[:, i] for i, k in enumerate(JC_NAMES)},
                           {k: jt[:, i] for i, k in enumerate(JC_NAMES)})


def acs_difference(T_model_from_acs, T_model_from_ref) -> dict:
    """How far an anatomical frame is from a reference frame of the same bone (same model frame).

    Parameters
    ----------
    T_model_from_acs : (4, 4) frame evaluated (e.g. the automatic ACS).
    T_model_from_ref : (4, 4) reference frame (e.g. the truth's own ACS).

    Returns
    -------
    dict: ``angle_deg`` (angle of the rotation between the frames), ``x_axis_deg``,
    ``y_axis_deg``, ``z_axis_deg`` (angle between corresponding axes), ``rotvec_ref_deg``
    (3,) (rotation vector of ``R_ref^T R_acs`` in the reference axes, degrees: about its
    x anterior, y proximal, z right), ``origin_mm`` (distance of the origins) and
    ``origin_ref_mm`` (3,) (the ACS origin in the reference frame, mm).
    """
    from scipy.spatial.transform import Rotation

    A, B = np.asarray(T_model_from_acs, float), np.asarray(T_model_from_ref, float)
    R = B[:3, :3].T @ A[:3, :3]
    rv = Rotation.from_matrix(R).as_rotvec()
    ax = [float(np.degrees(np.arctan2(np.linalg.norm(np.cross(A[:3, i], B[:3, i])), A[:3, i] @ B[:3, i])))
          for i in range(3)]
    o = B[:3, :3].T @ (A[:3, 3] - B[:3, 3])
    return {"angle_deg": float(np.degrees(np.linalg.norm(rv))), "x_axis_deg": ax[0], "y_axis_deg": ax[1],
            "z_axis_deg": ax[2], "rotvec_ref_deg": np.degrees(rv), "origin_mm": float(np.linalg.norm(o)),
            "origin_ref_mm": o}


def read_truth_frames(truth_dir) -> dict | None:
    """The truth's own anatomical frames ``{bone: T_model_from_acs (4, 4)}`` from
    ``truth_dir/shape.toml`` [anatomical_frames] (row-major 16 numbers), or None if absent."""
    import tomllib

    p = Path(truth_dir) / "shape.toml"
    if not p.is_file():
        return None
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{p}: cannot read ({exc})") from None
    frames = data.get("anatomical_frames") or {}
    out = {}
    for b, v in frames.items():
        a = np.asarray(v, float)
        if a.size != 16:
            raise InputError(f"{p}: [anatomical_frames] {b} must hold 16 numbers, got {a.size}")
        out[b] = a.reshape(4, 4)
    return out or None


# --- files ---------------------------------------------------------------------------

def evaluate_poses(est: dict, truth: dict, meshes: dict, camera=None, *, n_points: int = 2000,
                   success_mm: float = 1.5, seed: int = 0) -> dict:
    """mTRE and per-DOF camera-frame errors of several bones (no file I/O).

    Parameters
    ----------
    est, truth : bone name -> (N, 4, 4) ``T_world_from_model`` (NaN = no pose).
    meshes : bone name -> ``trimesh.Trimesh`` (model frame, mm).
    camera : Camera whose axes express the per-DOF errors; None skips them.
        The bone centre is the mesh's centroid (trimesh, area-weighted).
    n_points, seed : surface sampling for mTRE.
    success_mm : mTRE threshold of a successful instant.

    Returns
    -------
    dict bone -> {``tre``: :func:`summary_tre` plus ``n_missing`` (instants
    with a true pose but no estimate), ``mtre_mm``: (N,), ``dof``:
    {component: :func:`error_stats`} for :data:`DOF_COMPONENTS` plus
    ``in_plane_mm``, ``rotation_deg``; ``errors``: the per-instant arrays}.
    """
    out = {}
    for bone in est:
        A, B = _poses(est[bone]), _poses(truth[bone])
        if len(A) != len(B):
            raise ValueError(f"{bone}: {len(A)} estimated poses vs {len(B)} true poses")
        mesh = meshes[bone]
        pts = surface_points_model_mm(mesh, n_points, seed)
        m = mtre_mm(A, B, pts)
        tre = summary_tre(m, success_mm)
        tre["n_missing"] = int(np.sum(_valid(B) & ~_valid(A)))
        r = {"tre": tre, "mtre_mm": m}
        if camera is not None:
            # bone centre: trimesh's (area-weighted) surface centroid, else the points' mean
            centre = np.asarray(mesh.centroid if hasattr(mesh, "centroid") else pts.mean(axis=0), dtype=float)
            errs = pose_errors_camera(A, B, camera, centre)
            r["dof"] = {k: error_stats(errs[k]) for k in (*DOF_COMPONENTS, "in_plane_mm", "rotation_deg")}
            r["errors"] = errs
            r["centre_model_mm"] = centre
        out[bone] = r
    return out


def evaluate_output(out_dir, truth_dir, trial, *, n_points: int = 2000, success_mm: float = 1.5,
                    camera: str | None = None, seed: int = 0, acs: dict | None = None) -> dict:
    """Evaluate a tracking output folder against a truth folder.

    Parameters
    ----------
    out_dir, truth_dir : folders with ``<bone>.tra`` (and optionally ``kinematics.csv``).
    trial : path of ``trial.toml`` (or its folder), or a loaded ``core.io.trial.Trial``.
    n_points, success_mm, seed : see :func:`evaluate_poses`.
    camera : name of the camera whose axes express per-DOF errors (default: the first).
    acs : optional ``{'femur': T_model_from_acs, 'tibia': ...}`` frames for the
        like-with-like kinematics (default: the trial's automatic ACS,
        :func:`core.knee.anatomy.trial_acs`, as ``kneetrack track`` uses them).

    Returns
    -------
    dict: ``trial`` name, ``camera`` name, ``n_instants``, ``bones`` (per bone,
    see :func:`evaluate_poses`), ``not_evaluated`` (trial bones lacking a truth
    or an output file, with the reason), ``kinematics`` (agreement table of
    :data:`core.io.kinematics_csv.JC_COLUMNS` between the two folders'
    ``kinematics.csv`` as written, each in its own frames, so it mixes the tracking
    error with the ACS difference; None if either folder lacks the file), and, when
    femur and tibia were both evaluated:
    ``kinematics_same_frames`` (:func:`kinematics_same_frames` with the trial's ACS:
    the tracking error; None if the frames could not be found, reason in
    ``kinematics_same_frames_skipped``), ``acs_source`` ('automatic' | 'given'),
    ``acs_difference`` (bone -> :func:`acs_difference` of the ACS used from the
    truth's own frames, :func:`read_truth_frames`; None when the truth has none) and
    ``kinematics_acs_effect`` (agreement of the true poses' kinematics in the ACS used
    vs in the truth's own frames: what the ACS difference alone does; None likewise).

    Raises
    ------
    InputError
        Missing folders, unreadable files, no bone with both files, pose files
        (or kinematics files) of different lengths or different from the timeline.
    """
    from core.io.tra import read_tra

    out_dir, truth_dir = Path(out_dir), Path(truth_dir)
    for d, what in ((out_dir, "output"), (truth_dir, "truth")):
        if not d.is_dir():
            raise InputError(f"{d}: {what} folder not found")
    if isinstance(trial, (str, Path)):
        from core.io.trial import load_trial
        trial = load_trial(trial)
    cams = list(trial.cameras)
    if camera is None:
        cam_spec = cams[0]
    else:
        matches = [c for c in cams if c.name == camera]
        if not matches:
            raise InputError(f"{trial.path}: no camera {camera!r} (cameras: {', '.join(c.name for c in cams)})")
        cam_spec = matches[0]
    n_timeline = None
    try:
        n_timeline = int(trial.timeline().n_instants)
    except (AttributeError, NotImplementedError):
        pass

    est, truth, meshes, skipped = {}, {}, {}, {}
    for b in trial.bones:
        name = b.name
        pe, pt = out_dir / f"{name}.tra", truth_dir / f"{name}.tra"
        if not pt.is_file():
            skipped[name] = f"no {pt}"
            continue
        if not pe.is_file():
            skipped[name] = f"no {pe}"
            continue
        A, B = read_tra(pe), read_tra(pt)
        if hasattr(trial, "poses_from_tra"):  # pose files in the bone's pose-file frame (Autoscoper's for a cfg)
            A, B = trial.poses_from_tra(name, A), trial.poses_from_tra(name, B)
        if len(A) != len(B):
            raise InputError(f"{pe}: {len(A)} lines but {pt} has {len(B)}")
        if n_timeline is not None and len(B) != n_timeline:
            raise InputError(f"{pt}: {len(B)} lines but the trial's timeline has {n_timeline} instants")
        est[name], truth[name], meshes[name] = A, B, trial.load_mesh(name)
    if not est:
        detail = "; ".join(f"{k}: {v}" for k, v in skipped.items()) or "the trial has no bones"
        raise InputError(f"{out_dir}: no bone has both an output and a truth .tra file ({detail})")
    bones = evaluate_poses(est, truth, meshes, cam_spec.camera, n_points=n_points,
                           success_mm=success_mm, seed=seed)

    kin = None
    ke, kt = out_dir / "kinematics.csv", truth_dir / "kinematics.csv"
    if ke.is_file() and kt.is_file():
        E, R = read_kinematics_csv(ke), read_kinematics_csv(kt)
        if len(E) != len(R):
            raise InputError(f"{ke}: {len(E)} rows but {kt} has {len(R)}")
        if not np.array_equal(E.index, R.index):
            raise InputError(f"{ke}: index column differs from {kt}'s")
        kin = agreement_table(E.as_dict(), R.as_dict())
    n_inst = len(next(iter(truth.values())))
    result = {"trial": getattr(trial, "name", ""), "camera": cam_spec.name, "n_instants": int(n_inst),
              "bones": bones, "not_evaluated": skipped, "kinematics": kin}
    if "femur" in est and "tibia" in est:
        result.update(_same_frames(trial, est, truth, truth_dir, meshes, acs))
    return result


def _same_frames(trial, est: dict, truth: dict, truth_dir: Path, meshes: dict, acs: dict | None) -> dict:
    """The like-with-like entries of :func:`evaluate_output` (see there)."""
    from core.knee.anatomy import femur_acs, tibia_acs
    from core.knee.kinematics import JC_NAMES, grood_suntay

    side = getattr(trial, "side", "right")
    out = {"kinematics_same_frames": None, "acs_source": "given" if acs else "automatic",
           "acs_difference": None, "kinematics_acs_effect": None}
    acs = dict(acs or {})
    try:
        T_fa = np.asarray(acs["femur"], float) if "femur" in acs else femur_acs(meshes["femur"], side)
        T_ta = np.asarray(acs["tibia"], float) if "tibia" in acs else tibia_acs(meshes["tibia"], side)
    except (InputError, ValueError, IndexError, RuntimeError, np.linalg.LinAlgError) as exc:
        out["kinematics_same_frames_skipped"] = f"no anatomical frames on the trial's meshes ({exc})"
        return out
    out["acs_model"] = {"femur": T_fa, "tibia": T_ta}
    out["kinematics_same_frames"] = kinematics_same_frames(est, truth, T_fa, T_ta, side)
    ref = read_truth_frames(truth_dir)
    if ref and "femur" in ref and "tibia" in ref:
        out["acs_difference"] = {"femur": acs_difference(T_fa, ref["femur"]),
                                 "tibia": acs_difference(T_ta, ref["tibia"])}
        ja = np.atleast_2d(grood_suntay(truth["femur"], truth["tibia"], T_fa, T_ta, side).as_array())
        jr = np.atleast_2d(grood_suntay(truth["femur"], truth["tibia"], ref["femur"], ref["tibia"], side).as_array())
        out["kinematics_acs_effect"] = agreement_table({k: ja[:, i] for i, k in enumerate(JC_NAMES)},
                                                       {k: jr[:, i] for i, k in enumerate(JC_NAMES)})
    return out


def format_evaluation(result: dict, *, digits: int = 2) -> str:
    """Human-readable report of :func:`evaluate_output` (mTRE, per-DOF errors, kinematics)."""
    lines = [f"Trial {result.get('trial', '')!s}: {result['n_instants']} instants; "
             f"per-DOF errors in camera {result['camera']!r} axes (x, y in-plane; z out-of-plane)"]
    tre_rows = {}
    for bone, r in result["bones"].items():
        t = r["tre"]
        tre_rows[bone] = {"mmTRE_mm": t["mmTRE"], "peak_mm": t["peak"],
                          "success_%": 100 * t["success_rate"] if np.isfinite(t["success_rate"]) else math.nan,
                          "n": t["n"], "missing": t.get("n_missing", 0)}
    thr = next(iter(result["bones"].values()))["tre"]["success_mm"]
    lines += ["", format_table(tre_rows, title=f"mTRE (success: mTRE < {thr:g} mm)", digits=digits,
                               columns=("mmTRE_mm", "peak_mm", "success_%", "n", "missing"), first="bone")]
    for bone, r in result["bones"].items():
        if "dof" in r:
            lines += ["", format_table(r["dof"], title=f"{bone}: pose errors (estimate - truth)", digits=digits,
                                       columns=("MAD", "bias", "precision", "n"))]
    if result.get("not_evaluated"):
        lines += ["", "Not evaluated: " + "; ".join(f"{k} ({v})" for k, v in result["not_evaluated"].items())]
    same = result.get("kinematics_same_frames")
    if same:
        how = "the trial's automatic" if result.get("acs_source", "automatic") == "automatic" else "the given"
        lines += ["", format_table(same, digits=digits, title=(
            f"Tibiofemoral kinematics: tracking error (estimate - truth, both computed in {how} "
            f"anatomical frames)"))]
    diff = result.get("acs_difference")
    if diff:
        rows = {b: {"angle_deg": d["angle_deg"], "x_axis_deg": d["x_axis_deg"], "y_axis_deg": d["y_axis_deg"],
                    "z_axis_deg": d["z_axis_deg"], "origin_mm": d["origin_mm"]} for b, d in diff.items()}
        lines += ["", format_table(rows, digits=digits, first="bone",
                                   columns=("angle_deg", "x_axis_deg", "y_axis_deg", "z_axis_deg", "origin_mm"),
                                   title="Anatomical frames used vs the truth's own (not a tracking error)")]
        eff = result.get("kinematics_acs_effect")
        if eff:
            lines += ["", format_table(eff, digits=digits, columns=("MAD", "bias", "precision", "n"),
                                       title="Kinematics change from that frame difference alone "
                                             "(true poses: frames used - truth's own frames)")]
    if result.get("kinematics") and not same:
        lines += ["", format_table(result["kinematics"], digits=digits,
                                   title="Tibiofemoral kinematics (kinematics.csv files as written: estimate vs "
                                         "truth, each in its own anatomical frames)")]
    if result.get("kinematics_same_frames_skipped"):
        lines += ["", f"Kinematics in the same frames: not evaluated ({result['kinematics_same_frames_skipped']})"]
    return "\n".join(lines)


def to_jsonable(obj):
    """Convert a result (numpy arrays/scalars, NaN) into JSON-ready values (NaN -> None)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps_json(result: dict) -> str:
    """JSON text of a result (:func:`to_jsonable`), indented."""
    return json.dumps(to_jsonable(result), indent=2)
