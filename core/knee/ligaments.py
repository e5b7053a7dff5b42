"""Ligament endpoints (ACL, PCL, deep MCL): transfer from a template, storage, lengths.

* Endpoints are stored per ligament as ``(pt_femur_mm, pt_tibia_mm)``, each in its
  bone's **model** frame (mm).
* **Transfer** (paper §2.2.1, with coherent point drift in place of the SSM fit):
  the template bone is aligned to the subject bone by their ACS, then deformed
  onto it (joint region) by non-rigid CPD (Myronenko & Song 2010, Gaussian
  kernel ``beta_mm``, regularisation ``lam``); each template endpoint is
  expressed in barycentric coordinates of its nearest template face, the face's
  vertices are carried by the deformation, and the resulting point is projected
  onto the nearest face of the subject mesh.
* **Lengths**: L3D = distance between the endpoints; L2D = the same distance
  projected on the mid-sagittal plane, defined as the **femoral ACS x–y plane**
  (anterior–proximal, through the femoral origin; i.e. the ML component is
  dropped); phi = L3D / L2D.
* Files: CSV ``ligament,bone,x_mm,y_mm,z_mm`` (bone = femur | tibia), see
  :func:`save_ligament_endpoints`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["LIGAMENTS", "save_ligament_endpoints", "load_ligament_endpoints", "cpd_rigid",
           "cpd_deformable", "transfer_endpoints", "lengths_3d_mm", "lengths_2d_mm",
           "subsample_surface"]

#: Ligaments of the knee model, in this order everywhere.
LIGAMENTS = ("ACL", "PCL", "MCL")
#: Other spellings accepted when reading (the phantom calls the deep MCL "MCLd").
ALIASES = {"MCLD": "MCL", "DMCL": "MCL", "MCL_DEEP": "MCL"}


def _canon(name: str) -> str:
    n = str(name).strip()
    return ALIASES.get(n.upper(), n.upper() if n.upper() in LIGAMENTS else n)


# ----------------------------------------------------------------------------- files

def save_ligament_endpoints(path, endpoints: dict, *, overwrite: bool = False) -> None:
    """Write endpoints ``{name: (pt_femur_mm, pt_tibia_mm)}`` to CSV (atomic).

    Columns ``ligament,bone,x_mm,y_mm,z_mm``; one row per ligament and bone, in
    the bone's model frame.
    """
    lines = ["ligament,bone,x_mm,y_mm,z_mm"]
    for name, (pf, pt) in endpoints.items():
        for bone, p in (("femur", pf), ("tibia", pt)):
            p = np.asarray(p, float).reshape(3)
            lines.append(f"{name},{bone},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}")
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def load_ligament_endpoints(path) -> dict:
    """Read a CSV written by :func:`save_ligament_endpoints` -> ``{name: (pf (3,), pt (3,))}``.

    Names are canonicalised ("MCLd" -> "MCL"); every ligament needs both bones.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: ligament endpoint file not found")
    lines = [ln.strip() for ln in p.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
    if not lines or [h.strip() for h in lines[0].split(",")][:5] != ["ligament", "bone", "x_mm", "y_mm", "z_mm"]:
        raise InputError(f"{p}: expected header ligament,bone,x_mm,y_mm,z_mm")
    pts: dict[str, dict] = {}
    for i, ln in enumerate(lines[1:], 2):
        f = [x.strip() for x in ln.split(",")]
        if len(f) < 5:
            raise InputError(f"{p}:{i}: expected 5 fields")
        if f[1] not in ("femur", "tibia"):
            raise InputError(f"{p}:{i}: bone must be femur or tibia, got {f[1]!r}")
        try:
            pts.setdefault(_canon(f[0]), {})[f[1]] = np.array([float(v) for v in f[2:5]])
        except ValueError:
            raise InputError(f"{p}:{i}: not a number") from None
    out = {}
    for name, d in pts.items():
        if set(d) != {"femur", "tibia"}:
            raise InputError(f"{p}: ligament {name} needs a femur and a tibia row")
        out[name] = (d["femur"], d["tibia"])
    return out


# ----------------------------------------------------------------------------- CPD

def _sqdist(A, B):
    return np.maximum((A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * A @ B.T, 0.0)


def _posterior(X, TY, sigma2, w):
    M, D = TY.shape
    N = len(X)
    P = np.exp(-_sqdist(X, TY).T / (2.0 * sigma2))            # (M, N)
    c = (2.0 * np.pi * sigma2) ** (D / 2.0) * w / (1.0 - w) * M / N
    den = P.sum(0) + c
    return P / np.maximum(den, 1e-300)


def cpd_rigid(X, Y, *, w: float = 0.1, max_iter: int = 60, tol: float = 1e-6, scale: bool = True):
    """Rigid (+ isotropic scale) coherent point drift of Y (M, 3) onto X (N, 3).

    Returns ``(s, R, t)`` with ``Y' = s * Y @ R.T + t``.
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    N, D = X.shape
    M = len(Y)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    sigma2 = _sqdist(X, Y).sum() / (D * M * N)
    for _ in range(max_iter):
        TY = s * Y @ R.T + t
        P = _posterior(X, TY, sigma2, w)
        Np = P.sum()
        mux = (P.sum(0) @ X) / Np
        muy = (P.sum(1) @ Y) / Np
        Xh, Yh = X - mux, Y - muy
        A = Xh.T @ P.T @ Yh
        U, _, Vt = np.linalg.svd(A)
        C = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
        R = U @ C @ Vt
        yPy = (P.sum(1) * (Yh * Yh).sum(1)).sum()
        s_new = np.trace(A.T @ R) / yPy if scale else 1.0
        s = s_new
        t = mux - s * R @ muy
        old = sigma2
        sigma2 = max(((P.sum(0) * (Xh * Xh).sum(1)).sum() - s * np.trace(A.T @ R)) / (Np * D), 1e-8)
        if abs(old - sigma2) < tol * old:
            break
    return s, R, t


def _one_blas_thread():
    """Context limiting BLAS to one thread (small dense problems; much faster on a busy machine)."""
    try:
        from threadpoolctl import threadpool_limits
        return threadpool_limits(1)
    except ImportError:  # pragma: no cover
        import contextlib
        return contextlib.nullcontext()


def cpd_deformable(X, Y, **kw):
    """Non-rigid CPD (see :func:`_cpd_deformable`), run with one BLAS thread."""
    with _one_blas_thread():
        return _cpd_deformable(X, Y, **kw)


def _cpd_deformable(X, Y, *, beta_mm: float = 25.0, lam: float = 2.0, w: float = 0.1,
                    max_iter: int = 60, tol: float = 1e-5, sigma2_mm2: float | None = None,
                    n_eig: int = 80):
    """Non-rigid coherent point drift (Gaussian motion coherence) of Y (M, 3) onto X (N, 3).

    Returns a function ``displace(pts) -> (K, 3)`` giving the displacement field
    ``v(p) = sum_m exp(-|p - y_m|^2 / (2 beta^2)) W_m`` at any points (in Y's
    frame), and the moved template points ``Y + G W``. ``sigma2_mm2``: initial
    variance (default: Myronenko's all-pairs mean; pass ~25 mm² when Y is already
    aligned to X). ``n_eig``: rank of the kernel approximation.
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    N, D = X.shape
    M = len(Y)
    G = np.exp(-_sqdist(Y, Y) / (2.0 * beta_mm ** 2))
    # low-rank G ~ Q diag(L) Q^T (Myronenko's fast variant): the M x M solve becomes
    # a k x k one through the Woodbury identity
    ev, Q = np.linalg.eigh(G)
    k = min(M, n_eig)
    L, Q = ev[-k:], Q[:, -k:]
    L = np.maximum(L, 1e-9)
    W = np.zeros((M, D))
    sigma2 = _sqdist(X, Y).sum() / (D * M * N) if sigma2_mm2 is None else float(sigma2_mm2)
    TY = Y.copy()
    for _ in range(max_iter):
        P = _posterior(X, TY, sigma2, w)
        P1 = P.sum(1)
        Np = P1.sum()
        PX = P @ X
        B = PX / np.maximum(P1, 1e-12)[:, None] - Y
        # (G + c D^-1)^-1 B with D = diag(P1), c = lam sigma2, G ~ Q L Q^T
        dc = np.maximum(P1, 1e-12) / (lam * sigma2)
        DB = dc[:, None] * B
        S = np.diag(1.0 / L) + (Q.T * dc) @ Q
        W = DB - dc[:, None] * (Q @ np.linalg.solve(S, Q.T @ DB))
        TY = Y + (Q * L) @ (Q.T @ W)
        old = sigma2
        sigma2 = max(((P.sum(0) * (X * X).sum(1)).sum() - 2.0 * (PX * TY).sum()
                      + (P1 * (TY * TY).sum(1)).sum()) / (Np * D), 1e-8)
        if abs(old - sigma2) < tol * old:
            break

    def displace(pts):
        # consistent with the low-rank field at the template points: v(Y) = G W ~ Q L Q^T W
        p = np.atleast_2d(np.asarray(pts, float))
        Gp = np.exp(-_sqdist(p, Y) / (2.0 * beta_mm ** 2))
        return Gp @ (Q @ (Q.T @ W))

    return displace, TY


def subsample_surface(mesh, n: int, *, seed: int = 0) -> np.ndarray:
    """Deterministic (N, 3) subsample of a mesh's vertices (roughly uniform: face centres by area)."""
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices, float)
    if len(v) <= n:
        return v
    return v[rng.choice(len(v), n, replace=False)]


def transfer_endpoints(template_mesh, template_points_mm, template_T_model_from_acs, subject_mesh,
                       subject_T_model_from_acs, *, n_points: int = 500, radius_mm: float = 60.0,
                       beta_mm: float = 20.0, lam: float = 2.0):
    """Carry endpoints on a template bone onto a subject bone (CPD + barycentric projection).

    Parameters
    ----------
    template_mesh, subject_mesh : trimesh.Trimesh (mm, model frames).
    template_points_mm : (K, 3) points on/near the template surface (template model frame).
    template_T_model_from_acs, subject_T_model_from_acs : (4, 4) ACS of each bone,
        used for the initial alignment (the ACS origins superimposed).
    n_points : template vertices used by CPD (1.5x as many subject vertices), taken
        within ``radius_mm`` of the ACS origin (the joint region: shafts of different
        lengths do not pull the fit). beta_mm, lam : non-rigid CPD parameters.

    Returns
    -------
    (K, 3) points on the subject surface (subject model frame, mm).
    """
    import trimesh

    P = np.atleast_2d(np.asarray(template_points_mm, float))
    # template -> subject model frame through the ACS
    A = np.asarray(subject_T_model_from_acs, float) @ np.linalg.inv(np.asarray(template_T_model_from_acs, float))
    o = np.asarray(subject_T_model_from_acs, float)[:3, 3]

    def near(mesh, T, n, seed):
        v = np.asarray(mesh.vertices, float) @ T[:3, :3].T + T[:3, 3]
        v = v[np.linalg.norm(v - o, axis=1) < radius_mm]
        if len(v) > n:
            v = v[np.random.default_rng(seed).choice(len(v), n, replace=False)]
        return v

    Y = near(template_mesh, A, n_points, 1)
    X = near(subject_mesh, np.eye(4), int(1.5 * n_points), 2)
    displace, _ = cpd_deformable(X, Y, beta_mm=beta_mm, lam=lam, sigma2_mm2=25.0, max_iter=40)
    # barycentric coordinates on the nearest template faces
    closest, _, tri = trimesh.proximity.closest_point(template_mesh, P)
    faces = np.asarray(template_mesh.faces)[tri]                    # (K, 3)
    tri_pts = np.asarray(template_mesh.vertices, float)[faces]      # (K, 3, 3) template frame
    bary = trimesh.triangles.points_to_barycentric(tri_pts.reshape(-1, 3, 3), closest)
    V = tri_pts @ A[:3, :3].T + A[:3, 3]                            # ACS-aligned
    V = V + displace(V.reshape(-1, 3)).reshape(V.shape)
    moved = np.einsum("kj,kjd->kd", bary, V)
    off = (P - closest) @ A[:3, :3].T       # the point's (small) offset from its face
    proj, _, _ = trimesh.proximity.closest_point(subject_mesh, moved + off)
    return proj


# ----------------------------------------------------------------------------- lengths

def _apply_stack(T, p):
    """(…, 4, 4) poses applied to (K, 3) points -> (…, K, 3)."""
    T = np.asarray(T, float)
    return np.einsum("...ij,kj->...ki", T[..., :3, :3], p) + T[..., None, :3, 3]


def lengths_3d_mm(pts_femur_mm, pts_tibia_mm, T_femur_from_tibia) -> np.ndarray:
    """L3D for K ligaments: (K,) for one pose, (N, K) for (N, 4, 4) poses (mm)."""
    pt_f = _apply_stack(T_femur_from_tibia, np.asarray(pts_tibia_mm, float))
    return np.linalg.norm(pt_f - np.asarray(pts_femur_mm, float), axis=-1)


def lengths_2d_mm(pts_femur_mm, pts_tibia_mm, T_femur_from_tibia, T_femur_from_facs) -> np.ndarray:
    """L2D: lengths projected on the femoral ACS x–y (mid-sagittal) plane; shapes as :func:`lengths_3d_mm`."""
    pt_f = _apply_stack(T_femur_from_tibia, np.asarray(pts_tibia_mm, float))
    d = pt_f - np.asarray(pts_femur_mm, float)
    ml = np.asarray(T_femur_from_facs, float)[:3, 2]
    d_in = d - (d @ ml)[..., None] * ml
    return np.linalg.norm(d_in, axis=-1)
