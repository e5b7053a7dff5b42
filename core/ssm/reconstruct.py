"""Two-phase SSM reconstruction of one bone from static biplane pairs (seed paper 001, Lu et al. 2021).

Unknowns: the bone's pose in the reference pair's world frame ``T_world_from_model`` (the
model frame is the shape model's) and the shape coefficients (in SDs of each mode). In pair
``k`` the bone is at ``T_pair_from_ref[k] @ T_world_from_model``, the rigid motion of the
limb between pairs found from the lead beads (:mod:`core.ssm.beads`).

* **phase 1**: pose (6) + coefficients 1-10 (16 unknowns);
* **phase 2**: coefficients 11-20 with the pose and coefficients 1-10 fixed.

A model built with a separate size (similarity GPA, ``model.size_sd > 0``) adds one unknown
to phase 1: the log size factor in SDs of the training sizes (``size = exp(size_sd * z)``,
about the mean shape's centroid), within the same box as the coefficients.

Cost: minus the gradient correlation (:func:`core.registration.similarity.gradient_correlation`)
of the shape's DRR with every image of every pair, summed. The DRR is that of the homogeneous
pseudo-CT (700 HU inside, air outside; :mod:`core.ssm.pseudo_ct`) computed exactly from the
surface (:func:`core.ssm.mesh_drr.render_mesh_drr`: attenuation x path length, the pseudo-CT's
line integral with infinitesimal voxels) instead of voxelising the shape at 0.5 mm for each of
the ~2,000 candidate shapes: the voxel route costs ~0.3-1 s per candidate here, which would
make a reconstruction take ~30 min instead of seconds; the written result *is* voxelised at
0.5 mm (:func:`core.ssm.pseudo_ct.pseudo_ct_from_mesh`) and its DRR, rendered by
:func:`core.render.drr.render_drr`, is what the GUI overlays. Optimisers: the project's
CMA-ES (default) or the papers' real-coded GA (:mod:`core.registration.optimize`).

The 6-vector at the optimiser boundary is ``[t_mm(3), rotvec_deg(3)]`` in world axes,
rotating about the initial shape's centroid (:func:`core.geometry.transforms.perturb_about`).
:func:`reconstruct` returns a :class:`ReconResult`; it reports :class:`ReconProgress` after
every optimiser generation through ``progress`` and stops cleanly (returning the best shape
so far) when its ``cancel`` token (:class:`core.cancel.CancelToken`) is set. (The optimisers
of :mod:`core.registration.optimize` are callback-driven, so this long computation takes a
callback and a token rather than being a generator.)
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from core.errors import InputError
from core.geometry.camera import Camera
from core.geometry.transforms import perturb_about
from core.registration.optimize import minimize
from core.registration.similarity import gradient_correlation, prepare_fixed
from core.ssm.mesh_drr import render_mesh_drr
from core.ssm.model import ShapeModel, _MIRROR_Z

__all__ = ["StaticPair", "ReconOptions", "ReconProgress", "ReconResult", "reconstruct", "shape_vertices"]


@dataclass
class StaticPair:
    """One static biplane pair.

    Attributes
    ----------
    cameras : calibrated views (world frame of the calibrations).
    images : one (H, W) radiograph per camera (row 0 = top; any polarity).
    T_pair_from_ref : (4, 4) rigid motion of the limb from the reference pair to this one
        (world mm; identity for the reference pair).
    name : label.
    """

    cameras: list
    images: list
    T_pair_from_ref: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = ""


@dataclass
class ReconOptions:
    """Settings of :func:`reconstruct`.

    Attributes
    ----------
    optimizer : 'cmaes' or 'ga'.
    phase1_modes, total_modes : coefficients 1..phase1_modes in phase 1, the rest up to
        total_modes in phase 2 (the paper: 10 and 20; capped at the model's modes).
    image_px : width of the images the cost is computed at (resampled; height keeps the aspect).
    search_mm, search_deg : half-widths of the pose box around the initial guess.
    coefficient_sd : half-width of the coefficient box (SDs).
    phase1_evals, phase2_evals : evaluation budgets.
    popsize : CMA-ES population (None: its default) / GA population.
    supersample : DRR rays per pixel and axis.
    polarity : radiograph polarity ('auto', 'dark_bone', 'bright_bone').
    roi_margin : scored region = the initial shape's projected box grown by this fraction.
    seed : random seed.
    fit_size : fit the isotropic size in phase 1 when the model has a separate size (``size_sd > 0``).
    shape_prior : weight of the Gaussian shape prior: the cost gets ``shape_prior x n_images x
        sum(z^2) / 2`` over the fitted coefficients and size (in SDs), i.e. a shape far from the
        mean must buy its distance with image evidence (0: none, the box only).
    """

    optimizer: str = "cmaes"
    phase1_modes: int = 10
    total_modes: int = 20
    image_px: int = 160
    search_mm: float = 8.0
    search_deg: float = 8.0
    coefficient_sd: float = 3.0
    phase1_evals: int = 2400
    phase2_evals: int = 600
    popsize: int | None = None
    supersample: int = 2
    polarity: str = "auto"
    roi_margin: float = 0.25
    seed: int = 0
    fit_size: bool = True
    shape_prior: float = 0.0


@dataclass
class ReconProgress:
    """One step of a reconstruction: phase (1, 2), evaluations so far, best cost so far."""

    phase: int
    n_evals: int
    best_cost: float
    message: str = ""


@dataclass
class ReconResult:
    """Outcome of :func:`reconstruct`.

    Attributes
    ----------
    coefficients_sd : (n_modes,) shape coefficients (SDs; 0 beyond total_modes).
    T_world_from_model : (4, 4) pose in the reference pair.
    vertices_model_mm : (V, 3) reconstructed surface, model frame (mirrored for a left knee).
    faces : (F, 3) triangles (outward).
    cost : final cost (minus the summed GC; -n_images is perfect).
    n_evals : cost evaluations (both phases).
    time_s : wall time.
    phase_costs : cost after phase 1 and after phase 2.
    per_image_gc : GC of every image (pair-major) at the result.
    side : 'right' | 'left'.
    size_factor : isotropic size of the result relative to the model's instance (1 without a size fit).
    """

    coefficients_sd: np.ndarray
    T_world_from_model: np.ndarray
    vertices_model_mm: np.ndarray
    faces: np.ndarray
    cost: float
    n_evals: int
    time_s: float
    phase_costs: list
    per_image_gc: list
    side: str = "right"
    cancelled: bool = False
    size_factor: float = 1.0


def shape_vertices(model: ShapeModel, coefficients_sd, side: str = "right") -> np.ndarray:
    """(V, 3) instance vertices in the model frame, mirrored in z for a left knee."""
    v = model.instance_mm(coefficients_sd)
    return v @ _MIRROR_Z if side == "left" else v


class _Scorer:
    def __init__(self, model: ShapeModel, pairs: list, opts: ReconOptions, side: str, T0: np.ndarray):
        self.model = model
        self.side = side
        self.faces = np.asarray(model.faces if side == "right" else model.faces[:, ::-1], np.int64)
        self.ss = opts.supersample
        self.views = []
        v0 = shape_vertices(model, None, side)
        for k, pr in enumerate(pairs):
            for cam, img in zip(pr.cameras, pr.images):
                img = np.asarray(img)
                if img.shape[:2] != (cam.height_px, cam.width_px):
                    raise InputError(f"pair {pr.name or k}: image {img.shape[:2]} does not match camera "
                                     f"{cam.name or ''} size {(cam.height_px, cam.width_px)}")
                f = min(1.0, opts.image_px / cam.width_px)
                camf = cam.scaled(f)
                fixed = prepare_fixed(img, polarity=opts.polarity, fov_mask=None, level_factor=f)
                T = pr.T_pair_from_ref @ T0
                uv = camf.project(v0 @ T[:3, :3].T + T[:3, 3])
                lo, hi = uv.min(0), uv.max(0)
                m = opts.roi_margin * (hi - lo)
                roi = (max(0, int(lo[0] - m[0])), max(0, int(lo[1] - m[1])),
                       min(camf.width_px, int(hi[0] + m[0]) + 1), min(camf.height_px, int(hi[1] + m[1]) + 1))
                if roi[2] - roi[0] < 8 or roi[3] - roi[1] < 8:
                    raise InputError(f"pair {pr.name or k}: the bone at the initial pose is not in view of "
                                     f"camera {cam.name or ''}")
                self.views.append((camf, fixed, np.asarray(pr.T_pair_from_ref, float), roi))

    def per_image(self, vertices: np.ndarray, T: np.ndarray) -> list:
        out = []
        for camf, fixed, Tp, roi in self.views:
            drr = render_mesh_drr(vertices, self.faces, Tp @ T, camf, supersample=self.ss)
            out.append(float(gradient_correlation(fixed, drr, roi=roi)))
        return out

    def cost(self, vertices, T) -> float:
        return -float(np.sum(self.per_image(vertices, T)))


def reconstruct(model: ShapeModel, pairs: list, T_init_world_from_model: np.ndarray, *,
                options: ReconOptions | None = None, side: str = "right", progress=None,
                cancel=None) -> ReconResult:
    """Two-phase reconstruction (module docstring).

    Parameters
    ----------
    model : the bone's shape model.
    pairs : StaticPair list; ``pairs[0]`` is the reference (its ``T_pair_from_ref`` is used as given).
    T_init_world_from_model : (4, 4) initial pose of the model's mean shape in the reference pair.
    options : :class:`ReconOptions`.
    side : the knee imaged ('right' | 'left').
    progress : optional ``progress(ReconProgress)`` called after every generation.
    cancel : optional :class:`core.cancel.CancelToken`; when set, the run stops and the
        best result so far is returned (``ReconResult.cancelled``).
    """
    opts = options or ReconOptions()
    if not pairs:
        raise InputError("SSM reconstruction needs at least one static pair")
    if side not in ("right", "left"):
        raise InputError(f"side must be 'right' or 'left', got {side!r}")
    if opts.optimizer not in ("cmaes", "ga", "genetic"):
        raise InputError(f"unknown optimizer {opts.optimizer!r} (cmaes or ga)")
    t0 = time.perf_counter()
    T0 = np.asarray(T_init_world_from_model, float)
    sc = _Scorer(model, pairs, opts, side, T0)
    n1 = min(opts.phase1_modes, model.n_modes)
    n2 = min(opts.total_modes, model.n_modes)
    centre = T0[:3, :3] @ shape_vertices(model, None, side).mean(0) + T0[:3, 3]
    base = model.mean_mm.reshape(-1)
    B = model.modes * np.sqrt(model.variances_mm2)[:, None]     # (n, 3V): one SD per row
    mirror = side == "left"
    size_sd = model.size_sd if opts.fit_size else 0.0
    ns = 1 if size_sd > 0 else 0          # the size unknown (phase 1)
    c_model = model.mean_mm.mean(0)
    size = [1.0]

    def verts(b_full, size_factor=None):
        v = (base + b_full @ B).reshape(-1, 3)
        f = size[0] if size_factor is None else size_factor
        if f != 1.0:
            v = c_model + f * (v - c_model)
        return v * [1.0, 1.0, -1.0] if mirror else v

    prior = 0.5 * float(opts.shape_prior) * len(sc.views)
    n_evals = [0]
    phase = [1]
    b_fixed = np.zeros(model.n_modes)

    def callback(n, fbest, xbest):
        if progress is not None:
            progress(ReconProgress(phase[0], n_evals[0], float(fbest)))
        return bool(cancel is not None and cancel.is_set())

    def run(fun, x0, lo, hi, budget, seed):
        kw = {"callback": callback}
        if opts.optimizer in ("ga", "genetic"):
            pop = opts.popsize or 50
            kw.update(population=pop, generations=max(2, budget // pop))
        elif opts.popsize:
            kw["popsize"] = opts.popsize
        return minimize(fun, x0, lo, hi, method=opts.optimizer, seed=seed, max_evals=budget, **kw)

    def f1(x):
        n_evals[0] += 1
        b = b_fixed.copy()
        b[:n1] = x[6:6 + n1]
        f = float(np.exp(size_sd * x[6 + n1])) if ns else 1.0
        return sc.cost(verts(b, f), perturb_about(T0, x[:6], centre)) + prior * float(np.sum(x[6:] ** 2))

    w = np.r_[[opts.search_mm] * 3, [opts.search_deg] * 3, [opts.coefficient_sd] * (n1 + ns)]
    res1 = run(f1, np.zeros(6 + n1 + ns), -w, w, opts.phase1_evals, opts.seed)
    T = perturb_about(T0, res1.x[:6], centre)
    b_fixed[:n1] = res1.x[6:6 + n1]
    if ns:
        size[0] = float(np.exp(size_sd * res1.x[6 + n1]))
    phase_costs = [float(res1.fun)]
    cancelled = bool(cancel is not None and cancel.is_set())
    if n2 > n1 and not cancelled:
        phase[0] = 2

        def f2(x):
            n_evals[0] += 1
            b = b_fixed.copy()
            b[n1:n2] = x
            return sc.cost(verts(b), T) + prior * float(np.sum(x ** 2))

        w2 = np.full(n2 - n1, opts.coefficient_sd)
        res2 = run(f2, np.zeros(n2 - n1), -w2, w2, opts.phase2_evals, opts.seed + 1)
        b_fixed[n1:n2] = res2.x
        phase_costs.append(float(res2.fun))
        cancelled = bool(cancel is not None and cancel.is_set())
    v = verts(b_fixed)
    per = sc.per_image(v, T)
    return ReconResult(coefficients_sd=b_fixed.copy(), T_world_from_model=T, vertices_model_mm=v,
                       faces=sc.faces, cost=-float(np.sum(per)), n_evals=n_evals[0],
                       time_s=time.perf_counter() - t0, phase_costs=phase_costs, per_image_gc=per, side=side,
                       cancelled=cancelled, size_factor=size[0])
