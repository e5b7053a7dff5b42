"""Statistical shape model of one bone: template, training set preparation, GPA, PCA, the model file.

Frames: the model frame is the template's (``resources/knee_template``: a right knee, x
anterior, y proximal, z lateral = right; mm). A left bone is mirrored in its own x before
correspondence and a model instance is mirrored back (``side='left'``: z -> -z in the model
frame, faces flipped) for a left trial.

Shapes are rows ``x = vec(vertices)`` (3V,), ordered ``x0, y0, z0, x1, ...``; an instance is
``mean + modes.T @ (coefficients_sd * sqrt(variances))``: coefficients are in standard
deviations of each mode.

Fibula policy: the tibia model is the **tibia alone** (the largest connected component of the
template and of every training mesh); the fibula, a separate component in most data sets, is
dropped. Stray fragments are dropped from both bones too.

GPA: similarity by default in ``ssm build`` (each shape scaled to the mean size; the mean keeps
the training set's mean size in mm; ``size_sd`` in ``info`` is the SD of the training shapes'
log size), so the modes carry shape only and the fit and the reconstruction have a separate
isotropic size parameter; rigid GPA (``scale=False``) keeps the size in the modes.
Crop policy: every training bone is cut where the template ends along its long axis (femur
~165 mm above, tibia ~95 mm below the knee's anatomical origin), so all shapes cover the same
region whatever the length of the scanned bone (all nine staple knees are full-length bones).

Model file (``.npz``, :func:`save_model` / :func:`load_model`): ``format`` =
``kneetrack-ssm/1``, ``bone``, ``side`` ('right'), ``mean_mm`` (V, 3), ``modes`` (n, 3V)
orthonormal rows, ``variances_mm2`` (n,), ``faces`` (F, 3), ``landmark_names`` (L,),
``landmark_weights`` (L, V) (a landmark is ``landmark_weights @ vertices``; affine weights,
so they follow any rigid motion exactly), ``training_names``, ``training_subjects``,
``correspondence_rms_mm`` and ``info_json`` (provenance).
Landmark names: the anatomical-frame landmarks of :data:`core.knee.anatomy.LANDMARKS`
and ``ligament:<NAME>`` for the ligament endpoints of the template on this bone.
"""
from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from core.errors import InputError
from core.io.atomic import atomic_write_bytes

__all__ = ["ShapeModel", "save_model", "load_model", "prepare_bone_mesh", "side_from_name", "mirror_mesh",
           "template_bone", "landmark_weights", "gpa", "build_model", "fit_shape", "compactness",
           "generalisation_loso", "specificity", "MODEL_FORMAT", "BONES"]

MODEL_FORMAT = "kneetrack-ssm/1"
BONES = ("femur", "tibia")
#: Mirror of a model-frame (right-knee) shape into a left knee's frame.
_MIRROR_Z = np.diag([1.0, 1.0, -1.0])


@dataclass
class ShapeModel:
    """A point-distribution model of one bone (module docstring).

    Attributes
    ----------
    bone : 'femur' | 'tibia'.
    mean_mm : (V, 3) mean shape, model frame (right knee).
    modes : (n, 3V) orthonormal principal directions (rows).
    variances_mm2 : (n,) variance of each mode (mm^2, sample variance of the training set).
    faces : (F, 3) triangles of every instance (the template's).
    landmark_names : names of the carried landmarks.
    landmark_weights : (L, V) affine weights: landmark = weights @ vertices.
    training_names, training_subjects : the shapes it was built from.
    correspondence_rms_mm : (n_train,) RMS CPD residual of each training shape.
    info : provenance (template, options).
    """

    bone: str
    mean_mm: np.ndarray
    modes: np.ndarray
    variances_mm2: np.ndarray
    faces: np.ndarray
    landmark_names: list
    landmark_weights: np.ndarray
    training_names: list = field(default_factory=list)
    training_subjects: list = field(default_factory=list)
    correspondence_rms_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    info: dict = field(default_factory=dict)
    side: str = "right"

    @property
    def n_modes(self) -> int:
        return int(len(self.variances_mm2))

    @property
    def n_vertices(self) -> int:
        return int(len(self.mean_mm))

    def instance_mm(self, coefficients_sd=None) -> np.ndarray:
        """(V, 3) vertices of the shape with the given coefficients (in SDs; missing ones 0)."""
        x = self.mean_mm.reshape(-1).copy()
        if coefficients_sd is not None:
            b = np.asarray(coefficients_sd, float).reshape(-1)
            n = min(len(b), self.n_modes)
            if n:
                x += (b[:n] * np.sqrt(self.variances_mm2[:n])) @ self.modes[:n]
        return x.reshape(-1, 3)

    @property
    def size_sd(self) -> float:
        """SD of log size of the training shapes (similarity GPA); 0: size is in the modes (rigid GPA)."""
        return float(self.info.get("size_sd", 0.0))

    def landmarks_mm(self, vertices_mm: np.ndarray) -> dict:
        """Carried landmarks of an instance -> ``{name: (3,)}`` (same frame as the vertices)."""
        P = self.landmark_weights @ np.asarray(vertices_mm, float)
        return {n: P[i] for i, n in enumerate(self.landmark_names)}

    def mesh(self, coefficients_sd=None, side: str = "right") -> trimesh.Trimesh:
        """Instance as a Trimesh (a left one mirrored in z, faces flipped to stay outward)."""
        v = self.instance_mm(coefficients_sd)
        f = np.asarray(self.faces)
        if side == "left":
            v = v @ _MIRROR_Z
            f = f[:, ::-1]
        return trimesh.Trimesh(v, f, process=False)

    def coefficients_of(self, shape_mm: np.ndarray, n_modes: int | None = None) -> np.ndarray:
        """Coefficients (SD units) of a shape already aligned to the model frame."""
        n = self.n_modes if n_modes is None else min(n_modes, self.n_modes)
        d = np.asarray(shape_mm, float).reshape(-1) - self.mean_mm.reshape(-1)
        return (self.modes[:n] @ d) / np.sqrt(self.variances_mm2[:n])


# ----------------------------------------------------------------------------- file

def save_model(path, model: ShapeModel, *, overwrite: bool = False) -> None:
    """Write the model ``.npz`` atomically (refuses to replace unless ``overwrite``)."""
    buf = io.BytesIO()
    np.savez_compressed(
        buf, format=np.array(MODEL_FORMAT), bone=np.array(model.bone), side=np.array("right"),
        mean_mm=model.mean_mm.astype(np.float64), modes=model.modes.astype(np.float64),
        variances_mm2=model.variances_mm2.astype(np.float64), faces=model.faces.astype(np.int64),
        landmark_names=np.array(model.landmark_names, dtype=str),
        landmark_weights=model.landmark_weights.astype(np.float64),
        training_names=np.array(model.training_names, dtype=str),
        training_subjects=np.array(model.training_subjects, dtype=str),
        correspondence_rms_mm=np.asarray(model.correspondence_rms_mm, float),
        info_json=np.array(json.dumps(model.info)))
    atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)


def load_model(path) -> ShapeModel:
    """Read a model ``.npz``; InputError naming the file if it is missing or not a model."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: shape model file not found")
    try:
        z = np.load(p, allow_pickle=False)
    except Exception as exc:
        raise InputError(f"{p}: not a readable .npz shape model ({type(exc).__name__})") from None
    with z:
        if "format" not in z or str(z["format"]) != MODEL_FORMAT:
            raise InputError(f"{p}: not a kneetrack shape model (expected format {MODEL_FORMAT!r})")
        need = ("bone", "mean_mm", "modes", "variances_mm2", "faces", "landmark_names", "landmark_weights")
        miss = [k for k in need if k not in z]
        if miss:
            raise InputError(f"{p}: shape model lacks {', '.join(miss)}")
        mean = np.asarray(z["mean_mm"], float)
        modes = np.asarray(z["modes"], float)
        var = np.asarray(z["variances_mm2"], float)
        if mean.ndim != 2 or mean.shape[1] != 3 or modes.shape[1:] != (mean.size,) or len(var) != len(modes):
            raise InputError(f"{p}: inconsistent shape model arrays")
        return ShapeModel(
            bone=str(z["bone"]), mean_mm=mean, modes=modes, variances_mm2=var, faces=np.asarray(z["faces"], np.int64),
            landmark_names=[str(s) for s in z["landmark_names"]],
            landmark_weights=np.asarray(z["landmark_weights"], float),
            training_names=[str(s) for s in z["training_names"]] if "training_names" in z else [],
            training_subjects=[str(s) for s in z["training_subjects"]] if "training_subjects" in z else [],
            correspondence_rms_mm=np.asarray(z["correspondence_rms_mm"], float) if "correspondence_rms_mm" in z
            else np.zeros(0),
            info=json.loads(str(z["info_json"])) if "info_json" in z else {})


# ----------------------------------------------------------------------------- meshes

def side_from_name(path) -> str | None:
    """'left' / 'right' from a ``_l`` / ``_r`` / ``left`` / ``right`` token of a file name, else None."""
    toks = [t.lower() for t in re.split(r"[^A-Za-z0-9]+", Path(path).stem) if t]
    if any(t in ("l", "left") for t in toks):
        return "left"
    if any(t in ("r", "right") for t in toks):
        return "right"
    return None


def mirror_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Mirror image in x (a left bone -> a right bone), faces flipped to stay outward."""
    v = np.asarray(mesh.vertices, float) * [-1.0, 1.0, 1.0]
    return trimesh.Trimesh(v, np.asarray(mesh.faces)[:, ::-1], process=False)


def prepare_bone_mesh(mesh: trimesh.Trimesh, name: str = "mesh") -> trimesh.Trimesh:
    """Largest connected component (fragments and the fibula dropped); InputError unless it is closed."""
    parts = mesh.split(only_watertight=False)
    if len(parts) == 0:
        raise InputError(f"{name}: mesh has no faces")
    main = max(parts, key=lambda p: p.area)
    main.merge_vertices()
    e = np.sort(np.asarray(main.faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if not main.is_watertight or np.any(counts != 2):
        raise InputError(f"{name}: the bone surface is not closed (holes or open edges); "
                         f"repair it (e.g. fill holes) before building a shape model")
    if main.volume < 0:
        main.invert()
    return main


def landmark_weights(vertices_mm: np.ndarray, pts_mm: np.ndarray, *, min_neighbours: int = 12) -> np.ndarray:
    """Affine weights (L, V) with ``weights @ vertices == pts`` exactly (least-norm, Gaussian-weighted).

    Each point uses the vertices within ``max(8 mm, 1.3 x its distance to the nearest vertex)``
    (at least ``min_neighbours``), nearer ones favoured; the weights sum to 1, so the point
    follows any rigid (even affine) motion of its neighbourhood exactly.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(vertices_mm, float)
    P = np.atleast_2d(np.asarray(pts_mm, float))
    tree = cKDTree(V)
    W = np.zeros((len(P), len(V)))
    for i, p in enumerate(P):
        d0, _ = tree.query(p)
        r = max(8.0, 1.3 * d0)
        idx = np.asarray(tree.query_ball_point(p, r))
        if len(idx) < min_neighbours:
            _, idx = tree.query(p, k=min_neighbours)
        Q = V[idx]
        dist = np.linalg.norm(Q - p, axis=1)
        g = np.exp(-0.5 * (dist / r) ** 2)
        A = np.vstack([Q.T, np.ones(len(idx))])        # (4, k)
        b = np.append(p, 1.0)
        AG = A * g
        w = g * (A.T @ np.linalg.solve(AG @ A.T + 1e-9 * np.eye(4), b))
        W[i, idx] = w
    return W


@dataclass
class TemplateBone:
    """The remeshed template bone and its landmarks (model frame, mm)."""

    mesh: trimesh.Trimesh
    landmarks_mm: dict
    T_model_from_acs: np.ndarray
    long_axis: np.ndarray     # (3,) unit, from the articular end towards the cut shaft end


def _isotropic_remesh(V: np.ndarray, F: np.ndarray, face_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh (Botsch & Kobbelt 2004, ``gpytoolbox.remesh_botsch``) to ~``face_count`` faces.

    Edge length ``h`` from the area: an equilateral mesh of ``F`` faces of area ``A`` has
    ``h = sqrt(4 A / (sqrt(3) F))``. Uniform vertex density matters for CPD: its Gaussian mixture
    gives every template vertex the same share of the target surface, so a template dense at the
    condyles and sparse on the shaft (as a quadric decimation leaves it: 2-13 mm edges) pulls
    vertices along the surface towards the sparse parts. (The large slide measured before,
    12 mm RMS between two segmentations of one femur, came mostly from CPD's initial width:
    :func:`core.ssm.correspondence.correspond`.)
    """
    import warnings

    with warnings.catch_warnings():       # gpytoolbox 0.3 imports numpy.core (a DeprecationWarning under numpy 2)
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    area = float(trimesh.Trimesh(V, F, process=False).area)
    h = float(np.sqrt(4.0 * area / (np.sqrt(3.0) * face_count)))
    V2, F2 = gpytoolbox.remesh_botsch(np.asarray(V, np.float64), np.asarray(F, np.int32), i=20, h=h, project=True)
    return np.asarray(V2, float), np.asarray(F2, np.int64)


_TEMPLATE_CACHE: dict = {}


def template_bone(bone: str, *, face_count: int | None = None) -> TemplateBone:
    """The packaged knee template's bone (right), largest component, isotropically remeshed to ~``face_count`` faces.

    Default ``face_count``: femur 2,900 (~1,450 vertices, ~4.8 mm edges), tibia 2,200 (~1,100
    vertices, ~4.5 mm edges). Landmarks: the ACS landmarks of :data:`core.knee.anatomy.LANDMARKS` placed on the
    template's own ACS (condyle / plateau points 20 mm either side of the origin along z, the
    ``proximal`` / ``distal`` point 80 mm along +y / -y) and the ligament endpoints of
    ``resources/knee_template/ligament_endpoints.csv`` on this bone.
    """
    from core.knee.template import load_template

    if bone not in BONES:
        raise InputError(f"unknown bone {bone!r} (femur or tibia)")
    t = load_template("right")
    fc = int(face_count or (2900 if bone == "femur" else 2200))
    key = (bone, fc)
    if key not in _TEMPLATE_CACHE:
        mesh = prepare_bone_mesh(t.femur_mesh if bone == "femur" else t.tibia_mesh, f"template {bone}")
        V, F = _isotropic_remesh(mesh.vertices, mesh.faces, fc)
        _TEMPLATE_CACHE[key] = (V, F)
    V, F = _TEMPLATE_CACHE[key]
    mesh = prepare_bone_mesh(trimesh.Trimesh(V.copy(), F.copy(), process=False), f"template {bone} (remeshed)")
    T = t.T_femur_from_facs if bone == "femur" else t.T_tibia_from_tacs
    o, R = T[:3, 3], T[:3, :3]
    if bone == "femur":
        lm = {"medial_condyle": o - 20.0 * R[:, 2], "lateral_condyle": o + 20.0 * R[:, 2],
              "proximal": o + 80.0 * R[:, 1]}
    else:
        lm = {"medial_plateau": o - 20.0 * R[:, 2], "lateral_plateau": o + 20.0 * R[:, 2],
              "distal": o - 80.0 * R[:, 1]}
    k = 0 if bone == "femur" else 1
    for name, pair in t.ligaments.items():
        lm[f"ligament:{name}"] = np.asarray(pair[k], float)
    # towards the template's cut shaft end: proximal for the femur, distal for the tibia
    return TemplateBone(mesh, lm, np.asarray(T, float), (R[:, 1] if bone == "femur" else -R[:, 1]).copy())


# ----------------------------------------------------------------------------- GPA + PCA

def _kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(4, 4) rigid T minimising ||T(A) - B|| (A, B (N, 3) in correspondence)."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def _apply(T, P):
    return P @ T[:3, :3].T + T[:3, 3]


def _similarity(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, float]:
    """Similarity (Umeyama 1991) minimising ||s R A + t - B||: ``(T (4, 4) with s R in its block, s)``."""
    ca, cb = A.mean(0), B.mean(0)
    A0, B0 = A - ca, B - cb
    H = A0.T @ B0
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    s = float(np.trace(np.diag(S) @ D) / (A0 ** 2).sum())
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = cb - s * R @ ca
    return T, s


def _centroid_size(X: np.ndarray) -> float:
    return float(np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean()))


def gpa(shapes_mm: list, reference_mm: np.ndarray, *, scale: bool = False, max_iterations: int = 50,
        tol_mm: float = 1e-6, return_scales: bool = False):
    """Generalised Procrustes alignment, rigid or (``scale``) with an isotropic scale per shape.

    Parameters
    ----------
    shapes_mm : list of (V, 3) corresponded shapes (any frames).
    reference_mm : (V, 3) shape fixing the frame of the result (e.g. the template).
    scale : similarity GPA: every shape is scaled to the mean's size, and the mean keeps the
        training set's mean centroid size (so the model's mean is in real mm).
    return_scales : also return the (n,) factor applied to each shape (1 for rigid GPA).

    Returns
    -------
    aligned : (n, V, 3) shapes in the reference's frame; their mean is rigidly aligned to the reference.
    scales : (n,) only with ``return_scales``.
    """
    X = [np.asarray(s, float) for s in shapes_mm]
    ref = np.asarray(reference_mm, float)
    size0 = float(np.mean([_centroid_size(x) for x in X]))
    mean = ref if not scale else ref.mean(0) + (ref - ref.mean(0)) * (size0 / _centroid_size(ref))

    def align(x, target):
        if scale:
            T, _ = _similarity(x, target)
        else:
            T = _kabsch(x, target)
        return _apply(T, x)

    aligned = np.stack([align(x, mean) for x in X])
    for _ in range(max_iterations):
        new_mean = aligned.mean(0)
        new_mean = _apply(_kabsch(new_mean, ref), new_mean)
        if scale:   # fix the size of the mean (otherwise similarity GPA shrinks it)
            c = new_mean.mean(0)
            new_mean = c + (new_mean - c) * (size0 / _centroid_size(new_mean))
        aligned = np.stack([align(x, new_mean) for x in aligned])
        if np.sqrt(((new_mean - mean) ** 2).sum(1).mean()) < tol_mm:
            mean = new_mean
            break
        mean = new_mean
    if return_scales:
        scales = np.array([_centroid_size(a) / _centroid_size(x) for a, x in zip(aligned, X)])
        return aligned, scales
    return aligned


def build_model(bone: str, shapes_mm: list, faces: np.ndarray, landmark_names: list, landmark_w: np.ndarray,
                reference_mm: np.ndarray, *, names=None, subjects=None, max_modes: int = 20,
                correspondence_rms_mm=None, info: dict | None = None, scale: bool = False) -> ShapeModel:
    """GPA + PCA (scikit-learn) of corresponded shapes -> :class:`ShapeModel` (at most n - 1 modes).

    ``scale``: similarity GPA; the modes then carry shape only and the model's ``size_sd`` (the
    SD of the training shapes' log size relative to the mean) lets the fit and the
    reconstruction use a separate isotropic size parameter.
    """
    from sklearn.decomposition import PCA

    n = len(shapes_mm)
    if n < 2:
        raise InputError(f"a shape model needs at least 2 training shapes, got {n}")
    aligned, scales = gpa(shapes_mm, reference_mm, scale=scale, return_scales=True)
    X = aligned.reshape(n, -1)
    k = int(min(max_modes, n - 1))
    pca = PCA(n_components=k, svd_solver="full").fit(X)
    var = np.asarray(pca.explained_variance_, float)
    keep = var > 1e-9 * max(var.max(), 1e-30)
    info = dict(info or {}, total_variance_mm2=float(np.var(X, axis=0, ddof=1).sum()))
    if scale:
        rel = 1.0 / np.asarray(scales)      # each training shape's size relative to the mean
        info.update(gpa="similarity (size separate: size_sd)", size_sd=float(np.std(np.log(rel), ddof=1)),
                    training_size_rel=[float(r) for r in rel])
    else:
        info.setdefault("gpa", "rigid, no scaling")
    return ShapeModel(bone=bone, mean_mm=pca.mean_.reshape(-1, 3), modes=np.asarray(pca.components_)[keep],
                      variances_mm2=var[keep], faces=np.asarray(faces, np.int64), landmark_names=list(landmark_names),
                      landmark_weights=np.asarray(landmark_w, float), training_names=list(names or []),
                      training_subjects=list(subjects or []),
                      correspondence_rms_mm=np.asarray(correspondence_rms_mm if correspondence_rms_mm is not None
                                                       else np.zeros(n), float),
                      info=info)


def fit_shape(model: ShapeModel, shape_mm: np.ndarray, n_modes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Best model approximation of a corresponded shape: alignment + projection.

    Rigid alignment, or similarity if the model has a separate size (``model.size_sd > 0``:
    the size is then a free parameter of the fit, as in the reconstruction). Returns
    ``(approximation (V, 3) in the shape's frame and size, coefficients_sd)``. Iterates the
    alignment to the current approximation (a few rounds).
    """
    S = np.asarray(shape_mm, float)
    approx = model.mean_mm

    def align(A, B):
        return _similarity(A, B)[0] if model.size_sd > 0 else _kabsch(A, B)

    for _ in range(5):
        T = align(S, approx)
        b = model.coefficients_of(_apply(T, S), n_modes)
        approx = model.instance_mm(b)
    T = align(S, approx)
    return _apply(np.linalg.inv(T), approx), b


def compactness(model: ShapeModel, ks=(1, 5, 10, 20)) -> dict:
    """Fraction of the training variance explained by the first k modes (k capped at the modes there are)."""
    tot = float(model.info.get("total_variance_mm2", model.variances_mm2.sum()))
    c = np.cumsum(model.variances_mm2) / tot if tot > 0 else np.zeros(model.n_modes)
    return {k: float(c[min(k, model.n_modes) - 1]) if model.n_modes else 0.0 for k in ks}


def generalisation_loso(bone: str, shapes_mm: list, subjects: list, faces, reference_mm, *, max_modes: int = 20,
                        n_modes: int | None = None, scale: bool = False) -> dict:
    """Leave-one-subject-out: RMS vertex error (mm, in the held-out shape's own size) of each
    held-out shape's best model fit (:func:`fit_shape`) -> ``{subject: [rms_mm per shape]}``."""
    out = {}
    subjects = list(subjects)
    for s in sorted(set(subjects)):
        train = [x for x, t in zip(shapes_mm, subjects) if t != s]
        test = [x for x, t in zip(shapes_mm, subjects) if t == s]
        if len(train) < 2:
            continue
        m = build_model(bone, train, faces, [], np.zeros((0, len(reference_mm))), reference_mm, max_modes=max_modes,
                        scale=scale)
        errs = []
        for x in test:
            a, _ = fit_shape(m, x, n_modes)
            errs.append(float(np.sqrt(((a - x) ** 2).sum(1).mean())))
        out[s] = errs
    return out


def specificity(model: ShapeModel, shapes_mm: list, *, n_samples: int = 200, seed: int = 0) -> float:
    """Mean over random model instances (coefficients ~ N(0, 1); size ~ exp(N(0, size_sd)) for a
    model with a separate size) of the RMS vertex distance (mm) to the nearest training shape (rigidly aligned)."""
    rng = np.random.default_rng(seed)
    train = [np.asarray(s, float) for s in shapes_mm]
    d = []
    for _ in range(n_samples):
        x = model.instance_mm(rng.standard_normal(model.n_modes))
        if model.size_sd > 0:
            c = x.mean(0)
            x = c + (x - c) * float(np.exp(model.size_sd * rng.standard_normal()))
        best = np.inf
        for s in train:
            T = _kabsch(s, x)
            best = min(best, float(np.sqrt(((_apply(T, s) - x) ** 2).sum(1).mean())))
        d.append(best)
    return float(np.mean(d))
