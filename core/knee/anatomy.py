"""Anatomical coordinate systems (ACS) of the femur and tibia from their surfaces.

Axes (both bones, both sides; OpenSim style, right-handed):
**x anterior, y proximal, z to the subject's right** (= lateral for a right
knee, medial for a left knee). Results are poses ``T_model_from_acs``
(column vectors, mm): ``p_model = T_model_from_acs @ p_acs``.

Automatic method, in the spirit of Miranda et al. (2010):

* **Long axis** (both bones): initial axis = principal axis of the area-weighted
  surface; the knee end is the end whose slab is wider (femur: distal, tibia:
  proximal), measured on the 10 and 15 mm tip slabs (both condyles or the
  plateau, against a femoral-head cap, a malleolus or a cut shaft), which
  works on knee-CT segments and on full-length bones; the axis is then
  refined, twice, as the line through the centroids of shaft slices taken
  1.0–3.0 knee-end widths away from the knee end (the diaphysis).
* **Femur**: medial–lateral axis = axis of a least-squares cylinder fitted to the
  posterior/distal faces of both condyles (faces behind the shaft axis whose
  outward normals point posteriorly–distally): one trimmed circle per condyle in
  the sagittal plane, the axis being the line through the two centres (i.e. a
  cylinder per condyle with a common axis; robust to unequal medial/lateral
  radii), iterated twice. z = that axis (pointing right);
  y = long axis orthogonalised to z; x = y × z, anterior chosen as the side
  where the condyles protrude less from the shaft axis and where the bone
  reaches on the midline (the trochlea, not the intercondylar notch). Origin =
  midpoint of the two condyle centres (on the axis, between the condyles).
* **Tibia**: y = long axis (exact, the Grood–Suntay tibial axis). Plateau =
  upward-facing faces of the top slab; a first medial–lateral direction is
  their principal direction in the transverse plane; anterior = the side of
  the tuberosity (the long tail of the proximal-shaft cross-section). The
  compartment centres are the middles of the extents of the largest connected
  patch of plateau faces on each side of the spines; the ML axis runs through them
  (orthogonalised to y), x = y × z-ish pointing anterior, z = x × y. Origin =
  midpoint of the two compartment centres, at the median plateau height.

Everything is deterministic (no random sampling). Users may override either
frame with landmark-defined frames: :func:`load_landmark_frames`.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
from numba import njit
from scipy.optimize import least_squares

from core.errors import InputError

__all__ = ["femur_acs", "tibia_acs", "load_landmark_frames", "frames_from_landmarks",
           "fit_cylinder", "FemurAcsInfo"]


# ----------------------------------------------------------------------------- helpers

def _surface(mesh, *, largest_component: bool = False):
    """Face centres (F,3), unit normals (F,3), areas (F,) of a trimesh (mm)."""
    m = mesh
    if largest_component:
        parts = m.split(only_watertight=False)
        if len(parts) > 1:
            m = max(parts, key=lambda p: p.area)
    return (np.asarray(m.triangles_center, float), np.asarray(m.face_normals, float),
            np.asarray(m.area_faces, float))


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp_basis(a):
    """Two unit vectors completing ``a`` to an orthonormal basis."""
    a = _unit(a)
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = _unit(np.cross(a, t))
    return u, np.cross(a, u)


def _pca(pts, w=None):
    """Weighted centroid and principal directions (rows, by decreasing variance)."""
    w = np.ones(len(pts)) if w is None else np.asarray(w, float)
    c = (w[:, None] * pts).sum(0) / w.sum()
    d = pts - c
    C = (w[:, None] * d).T @ d / w.sum()
    ev, V = np.linalg.eigh(C)
    order = np.argsort(ev)[::-1]
    return c, V[:, order].T, ev[order]


def _width_2d(pts, axis):
    """Range of the points along their first principal direction in the plane ⟂ axis."""
    if len(pts) < 3:
        return 0.0
    q = pts - (pts @ axis)[:, None] * axis
    _, V, _ = _pca(q)
    s = q @ V[0]
    return float(s.max() - s.min())


@njit(cache=True)
def _component_labels(n, pairs):
    """Connected-component root (n,) of a graph given as an (E, 2) edge list (union-find).

    scipy's ``connected_components`` first sorts the edges into a CSR matrix,
    which cost 10x the neighbour search on ~400k edges per slice.
    """
    parent = np.arange(n)
    for e in range(pairs.shape[0]):
        a = pairs[e, 0]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        b = pairs[e, 1]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    return parent


def _main_cluster_centroid(pts, w, ax):
    """Area-weighted centroid of the largest connected cluster of a slice's points.

    Keeps the tibial shaft and drops the fibula (or stray fragments) in a slice
    ⟂ ``ax``; clusters by single linkage at 5 mm in the slice plane. Returns
    ``(centroid (3,), cluster area)``.
    """
    from scipy.spatial import cKDTree
    q = pts - (pts @ ax)[:, None] * ax
    pairs = cKDTree(q).query_pairs(5.0, output_type="ndarray")
    if len(pairs) == 0:
        return (w[:, None] * pts).sum(0) / w.sum(), w.sum()
    lab = _component_labels(len(q), pairs)
    big = lab == np.argmax(np.bincount(lab, weights=w))
    return (w[big, None] * pts[big]).sum(0) / w[big].sum(), w[big].sum()


def _long_axis(c, a, knee_end: str, hint=None):
    """Shaft axis of a long bone.

    Returns ``(pt, prox, tip, W, ax)``: a point on the axis (3,), the unit direction
    pointing proximally (3,), the knee-end tip coordinate along ``ax`` (measured from
    ``pt``), the knee-end width (mm) and the unit axis pointing away from the knee end.
    """
    _, V, _ = _pca(c, a)

    def tipw(ax, far_end):
        # width of the 10 and 15 mm tip slabs at one end: the knee end is the wider
        # one (femur: both condyles vs the head cap or a cut shaft; tibia: the
        # plateau vs a malleolus or a cut shaft)
        ss = c @ ax if far_end else -(c @ ax)
        t = ss.max()
        return sum(_width_2d(c[ss > t - d], ax) for d in (10.0, 15.0))

    if hint is not None:
        h = _unit(hint)
        ax = V[int(np.argmax(np.abs(V @ h)))]
        prox = ax if ax @ h > 0 else -ax
        ax = prox if knee_end == "distal" else -prox
    else:
        ax = V[0] if tipw(V[0], False) > tipw(V[0], True) else -V[0]
    s = c @ ax
    L = s.max() - s.min()
    pt = (a[:, None] * c).sum(0) / a.sum()
    for _ in range(3):
        s = (c - pt) @ ax
        tip = s.min()
        W = _width_2d(c[s < tip + 0.15 * L], ax)
        far = s.max()
        a0, a1 = tip + 1.0 * W, min(tip + 3.0 * W, far - 0.03 * L)
        if a1 - a0 < 0.5 * W:
            a0, a1 = tip + 0.6 * W, far - 0.03 * L
        edges = np.linspace(a0, a1, 9)
        cents = []
        for e0, e1 in zip(edges[:-1], edges[1:]):
            k = (s >= e0) & (s < e1)
            if k.sum() >= 10:
                cents.append(_main_cluster_centroid(c[k], a[k], ax))
        if len(cents) < 3:
            break
        wts = np.array([cw for _, cw in cents])
        cents = np.array([cc for cc, _ in cents])
        # a shaft slice has about the median surface area; drop flaring metaphysis
        # slices, slices cut off by the bone's end and slices where the fibula won
        okw = np.abs(wts - np.median(wts)) < 0.3 * np.median(wts)
        if okw.sum() >= 3:
            cents = cents[okw]
        cpt, Vc, _ = _pca(cents)
        for _ in range(3):  # trimmed line fit
            dd = cents - cpt
            dist = np.linalg.norm(dd - (dd @ Vc[0])[:, None] * Vc[0], axis=1)
            ok = dist < max(1.5, 2.5 * np.median(dist))
            if ok.sum() < 3 or ok.all():
                break
            cents = cents[ok]
            cpt, Vc, _ = _pca(cents)
        new = Vc[0] if Vc[0] @ ax > 0 else -Vc[0]
        ax, pt = new, cpt
    s = (c - pt) @ ax
    tip = s.min()
    W = _width_2d(c[s < tip + 0.15 * L], ax)
    prox = ax if knee_end == "distal" else -ax
    return pt, prox, tip, W, ax


def fit_cylinder(pts, axis0, point0, radius0):
    """Least-squares cylinder through points.

    Parameters
    ----------
    pts : (N, 3) points (mm). axis0 : (3,) initial axis direction.
    point0 : (3,) initial point on the axis. radius0 : initial radius (mm).

    Returns
    -------
    point (3,) on the axis (closest to ``point0``), unit axis (3,) (same sense as
    ``axis0``), radius_mm, rms residual (mm).
    """
    pts = np.asarray(pts, float)
    a0 = _unit(axis0)
    u, v = _perp_basis(a0)
    p0 = np.asarray(point0, float)

    def unpack(x):
        a = _unit(a0 + x[0] * u + x[1] * v)
        p = p0 + x[2] * u + x[3] * v
        return a, p, x[4]

    def res(x):
        a, p, r = unpack(x)
        d = pts - p
        rho = np.linalg.norm(d - (d @ a)[:, None] * a, axis=1)
        return rho - r

    x0 = np.array([0, 0, 0, 0, radius0], float)
    sol = least_squares(res, x0, loss="soft_l1", f_scale=1.0, x_scale="jac")
    keep = np.abs(res(sol.x)) < max(3.0 * np.median(np.abs(res(sol.x))) * 1.4826, 0.5)
    if keep.sum() > 20 and keep.sum() < len(pts):
        pts = pts[keep]
        sol = least_squares(res, sol.x, loss="soft_l1", f_scale=1.0, x_scale="jac")
    a, p, r = unpack(sol.x)
    p = p + ((p0 - p) @ a) * a
    return p, a, float(abs(r)), float(np.sqrt(np.mean(res(sol.x) ** 2)))


def _circle_fit_2d(q):
    """Algebraic (Kasa) circle fit to (N, 2) points -> centre (2,), radius."""
    A = np.column_stack([2 * q, np.ones(len(q))])
    b = (q ** 2).sum(1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c, float(np.sqrt(max(sol[2] + c @ c, 1e-9)))


def _check_side(side):
    s = str(side).lower()
    if s not in ("right", "left", "r", "l"):
        raise InputError(f"side must be 'right' or 'left', got {side!r}")
    return "right" if s.startswith("r") else "left"


def _pose(x, y, z, o):
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, o
    return T


class FemurAcsInfo(dict):
    """Diagnostics of :func:`femur_acs` (``return_info=True``).

    Keys: cylinder_point_mm (origin), cylinder_axis (z), cylinder_radius_mm (mean
    of the two condyle radii), cylinder_rms_mm, n_faces, condyle_centres_mm
    (two (3,) points, the left one first), condyle_radii_mm.
    """


# ----------------------------------------------------------------------------- femur

def femur_acs(mesh, side: str, *, proximal_hint=None, return_info: bool = False):
    """Femoral ACS from the bone surface (automatic, see module docstring).

    Parameters
    ----------
    mesh : trimesh.Trimesh of the femur in its model frame (mm).
    side : 'right' or 'left' (validated; the axes are x anterior, y proximal, z right).
    proximal_hint : optional (3,) direction (model frame) roughly proximal,
        overriding the knee-end detection.
    return_info : also return a :class:`FemurAcsInfo` (cylinder fit).

    Returns
    -------
    T_model_from_acs : (4, 4) pose; origin at the midpoint of the posterior-condyle
        cylinder axis between the condyles.
    """
    _check_side(side)
    c, n, a = _surface(mesh)
    pt, y, tip, W, ax = _long_axis(c, a, "distal", proximal_hint)
    s = (c - pt) @ ax  # distance from the distal tip side (increasing proximally)
    distal = s < tip + 0.6 * W
    cd = c[distal]
    # medial–lateral guess: widest direction of the distal slab
    q = cd - (cd @ y)[:, None] * y
    _, V, _ = _pca(q, a[distal])
    m0 = _unit(V[0] - (V[0] @ y) * y)
    ap = np.cross(y, m0)
    rel = (cd - pt) @ ap
    # anterior/posterior: (1) the posterior condyles protrude further from the shaft
    # axis than the trochlea; (2) the intercondylar notch opens posteriorly, so on
    # the ML midline of the distal third the bone stops well short of the posterior
    # extreme but reaches nearly to the anterior one (the trochlear groove).
    ml = (cd - pt) @ m0
    mid = (np.abs(ml - 0.5 * (ml.min() + ml.max())) < 0.06 * W) & (s[distal] < tip + 0.3 * W)
    protrusion = -rel.min() - rel.max()
    notch = ((rel[mid].min() - rel.min()) - (rel.max() - rel[mid].max())) if mid.sum() > 5 else 0.0
    if protrusion + 2.0 * notch < 0:
        ap = -ap  # now +ap is anterior
    # posterior-condyle faces: outer surface in the posterior–distal sector around a
    # guessed circle centre (one condyle radius ~ W/4 in from the posterior and
    # distal extremes), normals radial, away from the notch and the side walls
    rel = (c - pt) @ ap
    sd = s - tip                                   # height above the distal tip
    rg = 0.25 * W
    cx, cy = rel[distal].min() + rg, rg
    dx, dy = rel - cx, sd - cy
    rad = np.hypot(dx, dy)
    theta = np.degrees(np.arctan2(dy, dx)) % 360.0
    radial = (n @ ap * dx + n @ y * dy) / np.maximum(rad, 1e-9)
    mlc = (c - pt) @ m0
    mlc0 = 0.5 * (mlc[distal].min() + mlc[distal].max())
    sel = (distal & (theta > 150) & (theta < 255) & (rad > 0.6 * rg) & (radial > 0.8)
           & (np.abs(n @ m0) < 0.5) & (np.abs(mlc - mlc0) > 0.08 * W))
    P = c[sel]
    if len(P) < 30:
        raise InputError("femur_acs: too few posterior-condyle faces for the cylinder fit")
    # common sagittal circle (trimmed), then a least-squares cylinder
    Q = np.column_stack([(P - pt) @ ap, (P - pt) @ y])
    keep = np.ones(len(P), bool)
    for _ in range(4):
        c2, r2 = _circle_fit_2d(Q[keep])
        res2 = np.abs(np.linalg.norm(Q - c2, axis=1) - r2)
        keep = res2 < max(2.5 * 1.4826 * np.median(res2[keep]), 0.5)
    P = P[keep]
    p0 = pt + c2[0] * ap + c2[1] * y + ((P - pt) @ m0).mean() * m0
    p_ax, z, r, rms = fit_cylinder(P, m0, p0, r2)
    # refine: one cylinder per condyle, common direction, own axis position and
    # radius (robust to unequal medial/lateral radii); z = line through the centres
    tz = (P - p_ax) @ z
    split = 0.5 * (np.percentile(tz, 5) + np.percentile(tz, 95))
    groups = [tz < split, tz >= split]
    centres, radii = [p_ax, p_ax], [r, r]
    if min(g.sum() for g in groups) >= 15:
        u, v = _perp_basis(z)

        def unpack(xp):
            a = _unit(z + xp[0] * u + xp[1] * v)
            return a, [p_ax + xp[2] * u + xp[3] * v, p_ax + xp[4] * u + xp[5] * v], xp[6:8]

        def res(xp):
            a, cs, rs = unpack(xp)
            out = []
            for g, ck, rk in zip(groups, cs, rs):
                d = P[g] - ck
                out.append(np.linalg.norm(d - (d @ a)[:, None] * a, axis=1) - rk)
            return np.concatenate(out)

        sol = least_squares(res, np.array([0, 0, 0, 0, 0, 0, r, r], float), loss="soft_l1",
                            f_scale=1.0, x_scale="jac")
        a, cs, rs = unpack(sol.x)
        cen = [ck + (np.median(tz[g]) + (p_ax - ck) @ a) * a for g, ck in zip(groups, cs)]
        z_new = _unit(cen[1] - cen[0])
        # accept only a plausible refinement (noisy or fragmentary meshes keep the common cylinder)
        if (all(0.6 * r < abs(x) < 1.6 * r for x in rs) and abs(z_new @ z) > np.cos(np.radians(10))):
            centres, radii = cen, [float(abs(x)) for x in rs]
            rms = float(np.sqrt(np.mean(res(sol.x) ** 2)))
            z = z_new
            p_ax = 0.5 * (cen[0] + cen[1])
            r = float(np.mean(radii))
    y_o = _unit(y - (y @ z) * z)
    x = np.cross(y_o, z)
    if x @ ap < 0:
        z = -z
        x = -x
    T = _pose(x, y_o, z, p_ax)
    if return_info:
        return T, FemurAcsInfo(cylinder_point_mm=p_ax, cylinder_axis=z, cylinder_radius_mm=r,
                               cylinder_rms_mm=rms, n_faces=int(len(P)),
                               condyle_centres_mm=centres, condyle_radii_mm=radii)
    return T


# ----------------------------------------------------------------------------- tibia

def tibia_acs(mesh, side: str, *, proximal_hint=None, anterior_hint=None):
    """Tibial ACS from the bone surface (automatic, see module docstring).

    Parameters
    ----------
    mesh : trimesh.Trimesh of the tibia (optionally with the fibula) in its model frame (mm).
    side : 'right' or 'left' (validated; axes x anterior, y proximal, z right).
    proximal_hint, anterior_hint : optional (3,) model-frame directions roughly
        proximal / anterior, overriding the end and tuberosity heuristics.

    Returns
    -------
    T_model_from_acs : (4, 4) pose; origin at the plateau centre.
    """
    _check_side(side)
    m = mesh
    parts = m.split(only_watertight=False)
    if len(parts) > 1:
        m = max(parts, key=lambda p: p.area)
    c, n, a = _surface(m)
    pt, y, tip, W, ax = _long_axis(c, a, "proximal", proximal_hint)
    # ax points distally here; depth below the proximal tip:
    depth = (c - pt) @ ax - tip
    top = depth < 0.2 * W
    ct = c[top]
    up = top & (n @ y > 0.7)        # the plateau's articular (upward-facing) faces
    plat = up if up.sum() > 30 else top
    q = c[plat] - (c[plat] @ y)[:, None] * y
    _, V, _ = _pca(q, a[plat])
    m0 = _unit(V[0] - (V[0] @ y) * y)
    ap = np.cross(y, m0)
    if anterior_hint is not None:
        if ap @ np.asarray(anterior_hint, float) < 0:
            ap = -ap
    else:
        k = (depth > 0.35 * W) & (depth < 0.8 * W)
        if k.sum() > 10:
            d = (c[k] - pt) @ ap
            w = a[k]
            mu = (w * d).sum() / w.sum()
            skew = (w * (d - mu) ** 3).sum() / w.sum()
            if skew < 0:
                ap = -ap
    h = np.median(c[up] @ y) if up.sum() > 5 else (ct @ y).max()
    # compartment centres: the largest connected patch of upward faces on each side
    # of the spines (drops e.g. the top of a fused fibular head); ML axis through them
    centres = _compartment_centres(m, c, a, up, m0, y, W)
    if centres is not None:
        z_ml = centres[1] - centres[0]
        z_ml = _unit(z_ml - (z_ml @ y) * y)
        x = _unit(np.cross(y, z_ml))
        if x @ ap < 0:
            x = -x
        mid = 0.5 * (centres[0] + centres[1])
        origin = mid - (mid @ y) * y + h * y
    else:
        x = ap
        qx, qz = ct @ x, ct @ np.cross(x, y)
        origin = 0.5 * (qx.min() + qx.max()) * x + 0.5 * (qz.min() + qz.max()) * np.cross(x, y) + h * y
    z = np.cross(x, y)
    return _pose(x, y, z, origin)


def _compartment_centres(mesh, c, a, sel, m0, y, W):
    """Centres (2 x (3,)) of the largest connected selected-face patch on each side of
    the plateau's ML midline (±0.08 W excluded), or None.

    Centre = middle of the patch's 2–98 % extent along ``m0`` and along the AP
    direction ``y × m0`` (robust to a patch that is not a full disc), at the
    patch's area-weighted mean height along ``y``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    ap = np.cross(y, m0)
    ml = c @ m0
    mid = 0.5 * (ml[sel].min() + ml[sel].max())
    out = []
    adj = np.asarray(mesh.face_adjacency)
    for side_mask in (sel & (ml < mid - 0.08 * W), sel & (ml > mid + 0.08 * W)):
        idx = np.flatnonzero(side_mask)
        if len(idx) < 10:
            return None
        keep = side_mask[adj[:, 0]] & side_mask[adj[:, 1]]
        e = adj[keep]
        G = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(c), len(c)))
        _, lab = connected_components(G, directed=False)
        lab_s = lab[idx]
        big = idx[lab_s == np.argmax(np.bincount(lab_s, weights=a[idx]))]
        P = c[big]
        u0, u1 = np.percentile(P @ m0, [2, 98])
        v0, v1 = np.percentile(P @ ap, [2, 98])
        h = (a[big] * (P @ y)).sum() / a[big].sum()
        out.append(0.5 * (u0 + u1) * m0 + 0.5 * (v0 + v1) * ap + h * y)
    return out


# ----------------------------------------------------------------------------- landmarks

#: Landmark names per bone for :func:`frames_from_landmarks`.
LANDMARKS = {
    "femur": ("medial_condyle", "lateral_condyle", "proximal"),
    "tibia": ("medial_plateau", "lateral_plateau", "distal"),
}


def frames_from_landmarks(bone: str, landmarks: dict, side: str) -> np.ndarray:
    """ACS ``T_model_from_acs`` from landmark points (model frame, mm).

    femur: ``medial_condyle``, ``lateral_condyle`` (two points on the ML axis, e.g.
    the posterior-condyle circle centres or the epicondyles) and ``proximal`` (a
    point on the shaft axis, e.g. the hip centre). Origin = midpoint of the
    condyle points, z = towards the right one, y = ``proximal`` − origin
    orthogonalised to z, x = y × z.

    tibia: ``medial_plateau``, ``lateral_plateau`` (compartment centres) and
    ``distal`` (e.g. the ankle centre). Origin = midpoint of the plateau points,
    y = origin − ``distal`` (exact), z = towards the right point orthogonalised
    to y, x = y × z.
    """
    side = _check_side(side)
    try:
        pts = {k: np.asarray(landmarks[k], float).reshape(3) for k in LANDMARKS[bone]}
    except KeyError as exc:
        raise InputError(f"landmarks for {bone}: missing {exc.args[0]!r} "
                         f"(need {', '.join(LANDMARKS[bone])})") from None
    if bone == "femur":
        med, lat = pts["medial_condyle"], pts["lateral_condyle"]
        o = 0.5 * (med + lat)
        z = _unit(lat - med) if side == "right" else _unit(med - lat)
        y = _unit((pts["proximal"] - o) - ((pts["proximal"] - o) @ z) * z)
        return _pose(np.cross(y, z), y, z, o)
    med, lat = pts["medial_plateau"], pts["lateral_plateau"]
    o = 0.5 * (med + lat)
    y = _unit(o - pts["distal"])
    zr = (lat - med) if side == "right" else (med - lat)
    z = _unit(zr - (zr @ y) * y)
    return _pose(np.cross(y, z), y, z, o)


def load_landmark_frames(path, side: str | None = None) -> dict:
    """Read landmarks and return ``{bone: T_model_from_acs}`` for the bones given.

    Formats (model-frame coordinates in mm; landmark names in :data:`LANDMARKS`):

    * TOML::

        side = "right"                      # optional if ``side`` is passed
        [femur]
        medial_condyle = [x, y, z]
        lateral_condyle = [x, y, z]
        proximal = [x, y, z]
        [tibia]
        medial_plateau = [x, y, z]
        lateral_plateau = [x, y, z]
        distal = [x, y, z]

    * CSV with header ``bone,landmark,x_mm,y_mm,z_mm`` (one landmark per row).

    Either bone may be omitted (its automatic frame is then kept by the caller).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: landmark file not found")
    data: dict[str, dict] = {}
    if p.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{p}: invalid TOML ({exc})") from None
        side = side or doc.get("side")
        for bone in LANDMARKS:
            if bone in doc:
                data[bone] = dict(doc[bone])
    else:
        lines = [ln.strip() for ln in p.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
        if not lines or [h.strip() for h in lines[0].split(",")] != ["bone", "landmark", "x_mm", "y_mm", "z_mm"]:
            raise InputError(f"{p}: expected header bone,landmark,x_mm,y_mm,z_mm")
        for i, ln in enumerate(lines[1:], 2):
            f = [x.strip() for x in ln.split(",")]
            if len(f) != 5:
                raise InputError(f"{p}:{i}: expected 5 fields")
            try:
                data.setdefault(f[0], {})[f[1]] = [float(v) for v in f[2:]]
            except ValueError:
                raise InputError(f"{p}:{i}: not a number") from None
    if side is None:
        raise InputError(f"{p}: no side given (add side = \"right\"|\"left\")")
    out = {}
    for bone, lm in data.items():
        if bone not in LANDMARKS:
            raise InputError(f"{p}: unknown bone {bone!r} (femur or tibia)")
        try:
            out[bone] = frames_from_landmarks(bone, lm, side)
        except InputError as exc:
            raise InputError(f"{p}: {exc}") from None
    return out


def trial_acs(trial, acs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(T_femur_from_facs, T_tibia_from_tacs)`` of a trial's femur and tibia meshes.

    ``acs`` may give either frame (``{'femur': T, 'tibia': T}``, e.g. from
    :func:`load_landmark_frames`); the others are computed automatically.
    """
    acs = dict(acs or {})
    Tfa, Tta = acs.get("femur"), acs.get("tibia")
    Tfa = femur_acs(trial.load_mesh("femur"), trial.side) if Tfa is None else np.asarray(Tfa, float)
    Tta = tibia_acs(trial.load_mesh("tibia"), trial.side) if Tta is None else np.asarray(Tta, float)
    return Tfa, Tta
