"""Ligament-ratio model (paper §2.2.2) and flexion polynomials (Fig. 2C).

* phi = L3D / L2D of a ligament is predicted from the feature vector
  ``[phi_ct, dFE, dAA, dIER, dAP, dPD]``: the ratio at the CT (extended) pose and
  the deviations of flexion, adduction, internal rotation (deg), anterior and
  proximal translation (mm) from their values at the CT pose
  (:func:`ratio_features`). One :class:`RatioModel` (a scikit-learn random
  forest) per ligament, trained leave-one-subject-out on other subjects
  (:func:`train_leave_one_subject_out`). Then ``L3D* = phi_pred * L2D``.
* :func:`phantom_population` builds a training population (phantom knees of
  different shapes, varied flexion and lunge motions); :func:`train_ratio_models`
  trains one forest per ligament; :func:`predict_ligament_lengths_mm` gives
  ``L3D* = phi_pred * L2D`` at step-1 poses (MbMBT step 1).
* :func:`fit_flexion_polynomial`: third-order polynomial of a value (ligament
  length, S_V) against flexion, used by the MbMBT step 3.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FEATURES", "ratio_features", "RatioModel", "train_leave_one_subject_out",
           "fit_flexion_polynomial", "FlexionPolynomial", "train_ratio_models",
           "predict_ligament_lengths_mm", "phantom_population", "varied_joint", "RatioModelSet",
           "save_training_set", "load_training_set", "default_ratio_model", "TRAINING_FILE"]

#: Feature names (columns of :func:`ratio_features`).
FEATURES = ("phi_ct", "dFE_deg", "dAA_deg", "dIER_deg", "dAP_mm", "dPD_mm")


def ratio_features(phi_ct: float, jc, jc_ct) -> np.ndarray:
    """(N, 6) features ``[phi_ct, dFE, dAA, dIER, dAP, dPD]``.

    Parameters
    ----------
    phi_ct : the ligament's L3D/L2D at the CT pose.
    jc : JointCoordinates with (N,) arrays (or an (N, 6) array in JC_NAMES order).
    jc_ct : JointCoordinates (or (6,) array) at the CT pose.
    """
    a = jc.as_array() if hasattr(jc, "as_array") else np.asarray(jc, float)
    a0 = jc_ct.as_array() if hasattr(jc_ct, "as_array") else np.asarray(jc_ct, float)
    a = np.atleast_2d(a)
    d = a[:, :5] - np.asarray(a0, float).reshape(-1)[:5]
    return np.column_stack([np.full(len(a), float(phi_ct)), d])


@dataclass
class RatioModel:
    """Random-forest regressor of phi for one ligament.

    Attributes
    ----------
    ligament : name (informative).
    n_estimators, max_depth, min_samples_leaf, random_state : forest settings.
    residual : the forest learns ``phi - phi_ct`` (feature column 0) and
        :meth:`predict` adds ``phi_ct`` back (default). Trees are piecewise
        constant and cannot extrapolate in phi_ct, so a new subject whose phi_ct
        lies outside the training subjects' would otherwise get their ratios;
        ``False`` learns phi itself (the paper's literal formulation).
    """

    ligament: str = ""
    n_estimators: int = 200
    max_depth: int | None = None
    min_samples_leaf: int = 2
    random_state: int = 0
    residual: bool = True
    forest: object = field(default=None, repr=False)

    def fit(self, features, phi) -> "RatioModel":
        """Train on (N, 6) features and (N,) phi (rows with NaN are dropped)."""
        from sklearn.ensemble import RandomForestRegressor

        X = np.asarray(features, float)
        y = np.asarray(phi, float).reshape(-1)
        ok = np.all(np.isfinite(X), axis=1) & np.isfinite(y)
        self.forest = RandomForestRegressor(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                            min_samples_leaf=self.min_samples_leaf,
                                            random_state=self.random_state, n_jobs=1)
        self.forest.fit(X[ok], y[ok] - (X[ok, 0] if self.residual else 0.0))
        return self

    def predict(self, features) -> np.ndarray:
        """(N,) predicted phi (NaN where a feature is NaN)."""
        if self.forest is None:
            raise RuntimeError("RatioModel.predict before fit")
        X = np.atleast_2d(np.asarray(features, float))
        out = np.full(len(X), np.nan)
        ok = np.all(np.isfinite(X), axis=1)
        if ok.any():
            out[ok] = self.forest.predict(X[ok]) + (X[ok, 0] if self.residual else 0.0)
        return out


def train_leave_one_subject_out(features, phi, subject_ids, **model_kw):
    """Leave-one-subject-out predictions of phi.

    Parameters
    ----------
    features : (N, 6) rows from several subjects. phi : (N,) truth.
    subject_ids : (N,) labels; each subject's rows are predicted by a forest
        trained on all other subjects' rows.
    model_kw : :class:`RatioModel` settings.

    Returns
    -------
    predictions (N,), models ``{subject: RatioModel}`` (each trained without that subject).
    """
    X = np.asarray(features, float)
    y = np.asarray(phi, float)
    sid = np.asarray(subject_ids)
    pred = np.full(len(y), np.nan)
    models = {}
    for s in np.unique(sid):
        test = sid == s
        m = RatioModel(**model_kw).fit(X[~test], y[~test])
        pred[test] = m.predict(X[test])
        models[s.item() if hasattr(s, "item") else s] = m
    return pred, models


class FlexionPolynomial(np.poly1d):
    """``np.poly1d`` of a value against flexion (deg), with the fit's rms residual."""

    rms: float = float("nan")
    flexion_range_deg: tuple = (float("nan"), float("nan"))


def fit_flexion_polynomial(flexion_deg, values, order: int = 3) -> FlexionPolynomial:
    """Least-squares polynomial ``value(flexion_deg)`` (NaN pairs dropped); callable.

    Raises ValueError with fewer than ``order + 1`` finite samples.
    """
    x = np.asarray(flexion_deg, float).reshape(-1)
    y = np.asarray(values, float).reshape(-1)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < order + 1:
        raise ValueError(f"fit_flexion_polynomial: need {order + 1} finite samples, got {int(ok.sum())}")
    p = FlexionPolynomial(np.polyfit(x[ok], y[ok], order))
    p.rms = float(np.sqrt(np.mean((p(x[ok]) - y[ok]) ** 2)))
    p.flexion_range_deg = (float(x[ok].min()), float(x[ok].max()))
    return p


# ----------------------------------------------------------------------------- training data

def train_ratio_models(features: dict, phi: dict, **model_kw) -> dict:
    """One :class:`RatioModel` per ligament: ``{name: RatioModel}`` from ``{name: (N, 6)}``, ``{name: (N,)}``."""
    return {n: RatioModel(n, **model_kw).fit(features[n], phi[n]) for n in features}


def predict_ligament_lengths_mm(model, ratio_models: dict, T_femur_from_tibia) -> dict:
    """Model-predicted 3-D lengths ``L3D* = phi_pred * L2D`` (MbMBT step 1).

    Parameters
    ----------
    model : :class:`core.knee.model.KneeModel` of the subject.
    ratio_models : ``{name: RatioModel}`` trained on other subjects.
    T_femur_from_tibia : (4, 4) or (N, 4, 4) relative poses (e.g. single-body tracking).

    Returns
    -------
    ``{name: float or (N,)}`` (mm).
    """
    from core.knee.kinematics import grood_suntay
    from core.knee.model import ligament_lengths_2d_mm

    T = np.asarray(T_femur_from_tibia, float)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    eye = np.tile(np.eye(4), (len(T), 1, 1))
    jc = grood_suntay(eye, T, model.T_femur_from_facs, model.T_tibia_from_tacs, model.side)
    jc_ct = grood_suntay(np.eye(4), model.T_femur_from_tibia_ct, model.T_femur_from_facs,
                         model.T_tibia_from_tacs, model.side)
    L2 = ligament_lengths_2d_mm(model, T)
    out = {}
    for n, rm in ratio_models.items():
        if n not in model.phi_ct:
            continue
        L = rm.predict(ratio_features(model.phi_ct[n], jc, jc_ct)) * L2[n]
        out[n] = float(L[0]) if single else L
    return out


def varied_joint(profile: str, n: int, neutral_mm: float, rng) -> np.ndarray:
    """(n, 6) Grood–Suntay values: the phantom's 'flexion'/'lunge' profile with per-trial variation.

    Amplitudes (flexion x0.8–1.15, adduction, internal rotation, anterior x0.5–1.5,
    proximal and medial x0.5–2) are scaled at random and smooth noise (three
    harmonics, vanishing at both ends) is added to every component.
    """
    from core.phantom.motion import _profile

    s = np.linspace(0.0, 1.0, n)
    base = _profile(profile, s, neutral_mm)
    base[:, 4] -= neutral_mm
    k = np.array([rng.uniform(0.8, 1.15), rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5),
                  rng.uniform(0.5, 1.5), rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0)])
    out = base * k
    amp = np.array([1.5, 0.8, 2.0, 0.8, 0.4, 0.6])
    for c in range(6):
        ph = rng.uniform(0, 2 * np.pi, 3)
        out[:, c] += amp[c] * sum(np.sin((h + 1) * np.pi * s + ph[h]) / (h + 1) for h in range(3)) * np.sin(np.pi * s)
    out[:, 0] = np.maximum(out[:, 0], 0.0)
    out[:, 4] += neutral_mm
    return out


def phantom_population(n_subjects: int = 6, n_frames: int = 60, seed: int = 0, *,
                       voxel_size_mm: float = 1.5, side: str = "right", progress=None) -> list:
    """Phantom subjects of different shapes with knee models and planted motions.

    Subject i has shape ``KneeShape.random(seed + 101 + i)``, a knee model built
    from its meshes (automatic ACS, endpoints transferred from the template) and
    two trials ('flexion', 'lunge', :func:`varied_joint`) of ``n_frames`` instants.

    Returns
    -------
    list of dicts ``{subject, model, trials: [{profile, T (N,4,4), jc, L3, L2, phi, feats}]}``
    where L3/L2/phi/feats are ``{ligament: array}``.
    """
    import time

    from core.knee.kinematics import grood_suntay
    from core.knee.model import build_knee_model, ligament_lengths_2d_mm, ligament_lengths_mm, load_template
    from core.phantom.motion import relative_pose
    from core.phantom.shapes import KneeShape, make_knee, neutral_proximal_mm

    tpl = load_template(side)
    rng = np.random.default_rng(seed)
    subjects = []
    for i in range(n_subjects):
        t0 = time.perf_counter()
        shape = KneeShape.random(seed + 101 + i)
        knee = make_knee(shape, voxel_size_mm=voxel_size_mm, side=side)
        neutral = neutral_proximal_mm(shape)
        T_ct = relative_pose(0, 0, 0, 0, neutral, 0, side=side)
        model = build_knee_model(knee.meshes["femur"], knee.meshes["tibia"], side, T_ct, template=tpl)
        jc_ct = grood_suntay(np.eye(4), T_ct, model.T_femur_from_facs, model.T_tibia_from_tacs, side)
        trials = []
        for profile in ("flexion", "lunge"):
            joint = varied_joint(profile, n_frames, neutral, rng)
            T = np.stack([relative_pose(*row, side=side) for row in joint])
            eye = np.tile(np.eye(4), (len(T), 1, 1))
            jc = grood_suntay(eye, T, model.T_femur_from_facs, model.T_tibia_from_tacs, side)
            L3 = ligament_lengths_mm(model, T)
            L2 = ligament_lengths_2d_mm(model, T)
            trials.append(dict(profile=profile, T=T, jc=jc, L3=L3, L2=L2,
                               phi={n: L3[n] / L2[n] for n in model.names},
                               feats={n: ratio_features(model.phi_ct[n], jc, jc_ct) for n in model.names}))
        subjects.append(dict(subject=i, shape=shape, model=model, trials=trials))
        if progress:
            progress(f"  subject {i}: model + 2 motions in {time.perf_counter() - t0:.1f} s "
                     f"(phi_CT {', '.join(f'{n} {v:.3f}' for n, v in model.phi_ct.items())})")
    return subjects


# ----------------------------------------------------------------------------- default model

class RatioModelSet(dict):
    """``{ligament: RatioModel}`` with the call MbMBT uses (:meth:`predict_phi`)."""

    def predict_phi(self, name: str, phi_ct: float, deltas) -> np.ndarray:
        """phi for one ligament from (N, 5) deviations [dFE, dAA, dIER, dAP, dPD] from the CT pose."""
        d = np.atleast_2d(np.asarray(deltas, float))[:, :5]
        return self[name].predict(np.column_stack([np.full(len(d), float(phi_ct)), d]))


#: Training set shipped with the template (generated by benchmarks/make_knee_template.py).
TRAINING_FILE = "ratio_training.csv"


def save_training_set(path, subjects, *, overwrite: bool = False) -> None:
    """Write a :func:`phantom_population` as CSV: ``subject,ligament,phi,<FEATURES>`` (atomic)."""
    from core.io.atomic import atomic_write_text

    lines = ["subject,ligament,phi," + ",".join(FEATURES)]
    for s in subjects:
        for tr in s["trials"]:
            for n, X in tr["feats"].items():
                for x, ph in zip(X, tr["phi"][n]):
                    lines.append(f"{s['subject']},{n},{ph:.8f}," + ",".join(f"{v:.6f}" for v in x))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def load_training_set(path):
    """Read :func:`save_training_set` output -> ``(features {n: (N, 6)}, phi {n: (N,)}, subjects {n: (N,)})``."""
    from pathlib import Path

    from core.errors import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: ratio-model training set not found")
    rows = [ln.split(",") for ln in p.read_text(encoding="utf-8").splitlines()[1:] if ln.strip()]
    feats, phi, sid = {}, {}, {}
    for r in rows:
        n = r[1]
        feats.setdefault(n, []).append([float(v) for v in r[3:9]])
        phi.setdefault(n, []).append(float(r[2]))
        sid.setdefault(n, []).append(int(r[0]))
    return ({n: np.array(v) for n, v in feats.items()}, {n: np.array(v) for n, v in phi.items()},
            {n: np.array(v) for n, v in sid.items()})


_DEFAULT: dict = {}


def default_ratio_model(path=None, **model_kw) -> RatioModelSet:
    """Forests (one per ligament) trained on the shipped phantom population; cached.

    ``path`` defaults to ``resources/knee_template/ratio_training.csv``.
    """
    from core.knee.model import TEMPLATE_DIR

    key = (str(path or TEMPLATE_DIR / TRAINING_FILE), tuple(sorted(model_kw.items())))
    if key not in _DEFAULT:
        feats, phi, _ = load_training_set(key[0])
        _DEFAULT[key] = RatioModelSet(train_ratio_models(feats, phi, **model_kw))
    return _DEFAULT[key]
