"""Lead beads in static biplane pairs: detection, triangulation, rigid motion between pairs (RSA).

Radiostereometry (Karrholm 1989) as the seed paper uses it to put several static pairs, taken
at different limb poses, in one frame: in each pair the beads are found in both images
(:func:`detect_beads`), matched across the two views by the distance between their rays
(:func:`match_two_views`, Hungarian assignment) and triangulated (:func:`triangulate`: the
point nearest to all rays; the *triangulation residual* is the RMS distance of the point to
its rays, mm). Between pairs the bead sets are matched by their rigid-invariant distance
signatures and the rigid motion fitted (:func:`rigid_between`, Kabsch).

Frames: pixels (u right, v down, 0-based); points in the world frame of the calibrations, mm.
A manual bead list (:func:`read_bead_csv`) gives labelled picks instead of detection.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.errors import InputError
from core.geometry.camera import Camera

__all__ = ["detect_beads", "triangulate", "match_two_views", "PairBeads", "pair_beads", "rigid_between",
           "co_register", "read_bead_csv", "MIN_BEADS"]

#: Beads needed in a pair (and common to two pairs) for a rigid fit.
MIN_BEADS = 3


def detect_beads(image: np.ndarray, *, radius_px: tuple[float, float] = (1.0, 8.0), beads_dark: bool = True,
                 min_contrast: float = 0.25, min_circularity: float = 0.6) -> np.ndarray:
    """Centres (K, 2) ``(u, v)`` px of lead beads in a radiograph.

    Beads are the smallest, most attenuating round spots: a morphological top-hat with a
    disc larger than the largest bead removes the bone and soft tissue, the residue is
    thresholded at ``min_contrast`` x its maximum (and Otsu), and connected components of a
    bead's area (``radius_px``) and roundness (``min_circularity``, 4 pi A / P^2) are kept;
    each centre is the residue-weighted centroid (sub-pixel).

    Parameters
    ----------
    image : (H, W) radiograph (row 0 = top).
    radius_px : smallest and largest bead radius in pixels.
    beads_dark : True when beads (and bone) are dark, as in a raw radiograph.
    """
    img = np.asarray(image, np.float32)
    if img.ndim != 2:
        raise InputError(f"bead detection needs a 2-D image, got shape {img.shape}")
    a = (img.max() - img) if beads_dark else (img - img.min())
    k = int(2 * np.ceil(radius_px[1] * 1.5) + 1)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    th = cv2.morphologyEx(a, cv2.MORPH_TOPHAT, disc)
    top = float(th.max())
    if top <= 0:
        return np.zeros((0, 2))
    t8 = np.clip(th / top * 255.0, 0, 255).astype(np.uint8)
    otsu, _ = cv2.threshold(t8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = max(min_contrast * 255.0, float(otsu))
    mask = (t8 >= thr).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    amin, amax = np.pi * radius_px[0] ** 2 * 0.5, np.pi * radius_px[1] ** 2 * 1.6
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if not (amin <= area <= amax):
            continue
        comp = (lab == i).astype(np.uint8)
        cnts, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        per = cv2.arcLength(cnts[0], True) if cnts else 0.0
        circ = 4 * np.pi * area / per ** 2 if per > 0 else 1.0
        if area >= 12 and circ < min_circularity:
            continue
        x0, y0 = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
        w, h = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]
        # centroid of the residue over the component grown by one pixel (sub-pixel)
        u0, v0 = max(x0 - 1, 0), max(y0 - 1, 0)
        u1, v1 = min(x0 + w + 1, img.shape[1]), min(y0 + h + 1, img.shape[0])
        grown = cv2.dilate(comp, np.ones((3, 3), np.uint8))[v0:v1, u0:u1]
        wgt = th[v0:v1, u0:u1] * grown
        vv, uu = np.mgrid[v0:v1, u0:u1]
        s = float(wgt.sum())
        if s > 0:
            out.append(((uu * wgt).sum() / s, (vv * wgt).sum() / s))
    return np.array(out, float).reshape(-1, 2)


def _rays(cam: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cam.source_world_mm, cam.pixel_rays_world(np.atleast_2d(uv))


def triangulate(cameras: list, uvs: list) -> tuple[np.ndarray, float]:
    """Point nearest (least squares) to the rays of one bead in several views.

    Parameters
    ----------
    cameras : the views; uvs : one (2,) pixel position per view.

    Returns
    -------
    (3,) world point (mm) and the RMS distance of the point to its rays (mm).
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    rays = []
    for cam, uv in zip(cameras, uvs):
        o, d = _rays(cam, np.asarray(uv, float))
        d = d[0]
        Pm = np.eye(3) - np.outer(d, d)
        A += Pm
        b += Pm @ o
        rays.append((o, d, Pm))
    X = np.linalg.solve(A, b)
    res = [np.linalg.norm(Pm @ (X - o)) for o, d, Pm in rays]
    return X, float(np.sqrt(np.mean(np.square(res))))


def match_two_views(cam1: Camera, cam2: Camera, uv1: np.ndarray, uv2: np.ndarray, *,
                    max_gap_mm: float = 2.0) -> list:
    """Pairs ``(i, j)`` of detections in two views that are the same bead.

    The cost of a candidate is the closest distance between its two rays (mm); the
    assignment minimising the summed cost (scipy ``linear_sum_assignment``) is kept where
    the gap is below ``max_gap_mm``.
    """
    from scipy.optimize import linear_sum_assignment

    uv1, uv2 = np.atleast_2d(uv1), np.atleast_2d(uv2)
    if len(uv1) == 0 or len(uv2) == 0:
        return []
    o1, d1 = _rays(cam1, uv1)
    o2, d2 = _rays(cam2, uv2)
    C = np.zeros((len(uv1), len(uv2)))
    for i in range(len(uv1)):
        n = np.cross(d1[i], d2)
        nn = np.linalg.norm(n, axis=1)
        C[i] = np.abs((o2 - o1) @ n.T) / np.maximum(nn, 1e-12)
    r, c = linear_sum_assignment(C)
    return [(int(i), int(j)) for i, j in zip(r, c) if C[i, j] <= max_gap_mm]


@dataclass
class PairBeads:
    """Triangulated beads of one pair: ``pts_world_mm`` (K, 3), per-bead residuals (mm), labels."""

    pts_world_mm: np.ndarray
    residuals_mm: np.ndarray
    labels: list


def pair_beads(cameras: list, uvs: list, *, name: str = "pair", labels: list | None = None,
               max_gap_mm: float = 2.0) -> PairBeads:
    """Triangulate the beads of one pair.

    ``uvs``: per camera a (K_c, 2) array of detections (unlabelled, matched by
    :func:`match_two_views` on the first two cameras) or, with ``labels`` given, per camera
    a dict label -> (2,) (matched by label). InputError if fewer than :data:`MIN_BEADS`.
    """
    if len(cameras) < 2:
        raise InputError(f"{name}: bead triangulation needs two views, got {len(cameras)}")
    pts, res, labs = [], [], []
    if labels is not None or isinstance(uvs[0], dict):
        common = sorted(set.intersection(*[set(u) for u in uvs]))
        for lab in common:
            X, r = triangulate(cameras, [u[lab] for u in uvs])
            pts.append(X)
            res.append(r)
            labs.append(lab)
    else:
        for i, j in match_two_views(cameras[0], cameras[1], uvs[0], uvs[1], max_gap_mm=max_gap_mm):
            X, r = triangulate(cameras[:2], [uvs[0][i], uvs[1][j]])
            pts.append(X)
            res.append(r)
            labs.append(f"b{len(labs)}")
    if len(pts) < MIN_BEADS:
        raise InputError(f"{name}: {len(pts)} bead(s) seen in both views; at least {MIN_BEADS} are needed "
                         f"to co-register the pairs")
    return PairBeads(np.array(pts), np.array(res), labs)


def _kabsch(A, B):
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def _match_rigid(A: np.ndarray, B: np.ndarray, tol_mm: float) -> tuple[list, list]:
    """Matched indices of two unlabelled bead sets related by a rigid motion (RANSAC on triplets).

    Every triplet of ``A`` is tried against every ordered triplet of ``B`` whose three
    distances agree within ``tol_mm``; the motion with the most beads within ``tol_mm`` after
    the fit (then the smallest residual) wins. Beads seen in only one pair are left out.
    """
    from itertools import combinations, permutations

    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    dA, dB = cdist(A, A), cdist(B, B)
    best = (0, np.inf, [], [])
    for i, j, k in combinations(range(len(A)), 3):
        for p, q, r in permutations(range(len(B)), 3):
            if (abs(dA[i, j] - dB[p, q]) > tol_mm or abs(dA[j, k] - dB[q, r]) > tol_mm
                    or abs(dA[i, k] - dB[p, r]) > tol_mm):
                continue
            T = _kabsch(A[[i, j, k]], B[[p, q, r]])
            D = cdist(A @ T[:3, :3].T + T[:3, 3], B)
            ra, rb = linear_sum_assignment(D)
            ok = D[ra, rb] < tol_mm
            n, e = int(ok.sum()), float(np.sqrt(np.mean(D[ra, rb][ok] ** 2))) if ok.any() else np.inf
            if n > best[0] or (n == best[0] and e < best[1]):
                best = (n, e, list(ra[ok]), list(rb[ok]))
    return best[2], best[3]


def rigid_between(ref: PairBeads, other: PairBeads, *, labelled: bool = False,
                  name: str = "pair", tol_mm: float = 1.5) -> tuple[np.ndarray, float, int]:
    """Rigid motion ``T_other_from_ref`` (4, 4) of the bead set, its RMS fit residual (mm) and beads used.

    Unlabelled beads are matched by :func:`_match_rigid` (triplets whose distances agree
    within ``tol_mm``, the motion explaining the most beads); labelled ones by label.
    """

    if labelled:
        common = [l for l in ref.labels if l in other.labels]
        ia = [ref.labels.index(l) for l in common]
        ib = [other.labels.index(l) for l in common]
    else:
        ia, ib = _match_rigid(ref.pts_world_mm, other.pts_world_mm, tol_mm)
    if len(ia) < MIN_BEADS:
        raise InputError(f"{name}: only {len(ia)} bead(s) match the reference pair; at least {MIN_BEADS} needed")
    A = ref.pts_world_mm[ia]
    B = other.pts_world_mm[ib]
    T = _kabsch(A, B)
    r = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1)
    return T, float(np.sqrt(np.mean(r ** 2))), len(ia)


def co_register(pairs_beads: list, *, labelled: bool = False, names: list | None = None) -> tuple[list, list]:
    """``T_pair_from_ref`` for every pair (the first is the reference) and each fit's RMS residual (mm)."""
    names = names or [f"pair {k}" for k in range(len(pairs_beads))]
    Ts, res = [np.eye(4)], [0.0]
    for k in range(1, len(pairs_beads)):
        T, r, _ = rigid_between(pairs_beads[0], pairs_beads[k], labelled=labelled, name=names[k])
        Ts.append(T)
        res.append(r)
    return Ts, res


def read_bead_csv(path) -> dict:
    """Manual bead picks: CSV ``pair,camera,bead,u_px,v_px`` -> ``{pair: {camera: {bead: (2,)}}}``.

    ``pair`` is the 0-based pair (frame) index, ``camera`` a camera name of the trial,
    ``bead`` any label (the same bead has the same label in every image where it is seen).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: bead list not found")
    out: dict = {}
    with p.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    if not rows or [h.strip() for h in rows[0]] != ["pair", "camera", "bead", "u_px", "v_px"]:
        raise InputError(f"{p}: expected header pair,camera,bead,u_px,v_px")
    for i, r in enumerate(rows[1:], 2):
        if not any(x.strip() for x in r):
            continue
        if len(r) != 5:
            raise InputError(f"{p}:{i}: expected 5 fields")
        try:
            k, u, v = int(r[0]), float(r[3]), float(r[4])
        except ValueError:
            raise InputError(f"{p}:{i}: pair must be an integer and u_px, v_px numbers") from None
        out.setdefault(k, {}).setdefault(r[1].strip(), {})[r[2].strip()] = np.array([u, v])
    return out
