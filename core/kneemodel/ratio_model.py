"""Ligament-ratio model (paper §2.2.2) and flexion polynomials (Fig. 2C).

* phi = L3D / L2D of a ligament is predicted from the feature vector
  ``[phi_ct, dFE, dAA, dIER, dAP, dPD]``: the ratio at the CT (extended) pose and
  the deviations of flexion, adduction, internal rotation (deg), anterior and
  proximal translation (mm) from their values at the CT pose
  (:func:`ratio_features`). One :class:`RatioModel` (a scikit-learn random
  forest) per ligament, trained leave-one-subject-out on other subjects
  (:func:`train_leave_one_subject_out`). Then ``L3D* = phi_pred * L2D``.
* :func:`fit_flexion_polynomial`: third-order polynomial of a value (ligament
  length, S_V) against flexion, used by the MbMBT step 3.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FEATURES", "ratio_features", "RatioModel", "train_leave_one_subject_out",
           "fit_flexion_polynomial", "FlexionPolynomial"]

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
    """

    ligament: str = ""
    n_estimators: int = 200
    max_depth: int | None = None
    min_samples_leaf: int = 2
    random_state: int = 0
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
        self.forest.fit(X[ok], y[ok])
        return self

    def predict(self, features) -> np.ndarray:
        """(N,) predicted phi (NaN where a feature is NaN)."""
        if self.forest is None:
            raise RuntimeError("RatioModel.predict before fit")
        X = np.atleast_2d(np.asarray(features, float))
        out = np.full(len(X), np.nan)
        ok = np.all(np.isfinite(X), axis=1)
        if ok.any():
            out[ok] = self.forest.predict(X[ok])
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
