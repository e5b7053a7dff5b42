"""Ligament-ratio model (paper §2.2.2) and flexion polynomials (Fig. 2C).

* phi = L3D / L2D of a ligament is predicted from the feature vector
  ``[phi_ct, dFE, dAA, dIER, dAP, dPD]``: the ratio at the CT (extended) pose and
  the deviations of flexion, adduction, internal rotation (deg), anterior and
  proximal translation (mm) from their values at the CT pose
  (:func:`ratio_features`). One :class:`RatioModel` (a scikit-learn random
  forest) per ligament, trained leave-one-subject-out on other subjects
  (:func:`train_leave_one_subject_out`). Then ``L3D* = phi_pred * L2D``.
* :func:`train_ratio_models` trains one forest per ligament on a training set
  (``ratio_training.csv`` of the template, :func:`load_training_set`; it is
  generated from phantom knees by :mod:`core.phantom.ratio_population`);
  :func:`default_ratio_model` is the packaged one.
  :func:`core.knee.model.predict_ligament_lengths_mm` gives
  ``L3D* = phi_pred * L2D`` at step-1 poses (MbMBT step 1).
* :func:`fit_flexion_polynomial`: third-order polynomial of a value (ligament
  length, S_V) against flexion, used by the MbMBT step 3.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text
from core.knee.template import TEMPLATE_DIR

__all__ = ["FEATURES", "ratio_features", "RatioModel", "train_leave_one_subject_out",
           "fit_flexion_polynomial", "FlexionPolynomial", "train_ratio_models", "RatioModelSet", "ConstantRatio",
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
        # imported here: sklearn.ensemble takes ~2 s to import, and every CLI command
        # imports this module (through core.knee.model) whether it trains a forest or not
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


# ----------------------------------------------------------------------------- default model

@dataclass
class ConstantRatio:
    """phi = phi_CT at every pose (feature column 0): the paper's uniform scaling factor.

    Used by :func:`default_ratio_model` for the ligaments the template declares
    ``ratio_constant`` (those whose forest, trained on the shipped population, was less
    accurate than phi_CT on real knees: ``benchmarks/bench_ratio_model.py``).
    """

    ligament: str = ""

    def predict(self, features) -> np.ndarray:
        """(N,) phi_CT (NaN where a feature is NaN)."""
        X = np.atleast_2d(np.asarray(features, float))
        return np.where(np.all(np.isfinite(X), axis=1), X[:, 0], np.nan)


class RatioModelSet(dict):
    """``{ligament: RatioModel | ConstantRatio}`` (what :func:`default_ratio_model` returns)."""


#: Training set shipped with the template (generated by benchmarks/make_knee_template.py).
TRAINING_FILE = "ratio_training.csv"


def save_training_set(path, subjects, *, overwrite: bool = False) -> None:
    """Write a training population as CSV: ``subject,ligament,phi,<FEATURES>`` (atomic).

    ``subjects``: list of ``{subject, trials: [{feats: {name: (N, 6)}, phi: {name: (N,)}}]}``
    (:func:`core.phantom.ratio_population.phantom_population`).
    """
    lines = ["subject,ligament,phi," + ",".join(FEATURES)]
    for s in subjects:
        for tr in s["trials"]:
            for n, X in tr["feats"].items():
                for x, ph in zip(X, tr["phi"][n]):
                    lines.append(f"{s['subject']},{n},{ph:.8f}," + ",".join(f"{v:.6f}" for v in x))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def load_training_set(path):
    """Read :func:`save_training_set` output -> ``(features {n: (N, 6)}, phi {n: (N,)}, subjects {n: (N,)})``."""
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


def _constant_ligaments(template_dir: Path) -> tuple:
    import tomllib

    p = template_dir / "template.toml"
    if not p.is_file():
        return ()
    return tuple(tomllib.loads(p.read_text(encoding="utf-8")).get("ratio_constant", ()))


def default_ratio_model(path=None, **model_kw) -> RatioModelSet:
    """The packaged ratio model: one forest per ligament, trained on the shipped population; cached.

    ``path`` defaults to ``resources/knee_template/ratio_training.csv`` (real-knee variants,
    ``benchmarks/make_knee_template.py``). With the default path, the ligaments listed as
    ``ratio_constant`` in the template's ``template.toml`` get :class:`ConstantRatio` instead.
    """
    key = (str(path or TEMPLATE_DIR / TRAINING_FILE), tuple(sorted(model_kw.items())))
    if key not in _DEFAULT:
        feats, phi, _ = load_training_set(key[0])
        models = train_ratio_models(feats, phi, **model_kw)
        if path is None:
            for n in _constant_ligaments(TEMPLATE_DIR):
                models[n] = ConstantRatio(n)
        _DEFAULT[key] = RatioModelSet(models)
    return _DEFAULT[key]
