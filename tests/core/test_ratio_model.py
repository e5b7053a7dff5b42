"""Ratio model: features, forest fit/predict, leave-one-subject-out, flexion polynomials, the
ligament-length predictor MbMBT uses."""
from __future__ import annotations

import numpy as np
import pytest

from core.geometry.transforms import make_pose
from core.knee.kinematics import JointCoordinates, relative_pose_from_joint
from core.knee.model import (
    KneeModel,
    default_ratio_model,
    ligament_lengths_2d_mm,
    ligament_lengths_mm,
    ligament_ratios,
    predict_ligament_lengths_mm,
)
from core.knee.ratio_model import (
    FEATURES,
    RatioModel,
    fit_flexion_polynomial,
    ratio_features,
    train_leave_one_subject_out,
    train_ratio_models,
)
from core.registration.mbmbt import KneeTerms, predict_target_lengths


def test_features_are_deviations_from_ct():
    jc = JointCoordinates.from_array(np.array([[30.0, 1.0, 5.0, 2.0, -24.0, 0.5],
                                               [60.0, 2.0, 9.0, 4.0, -25.0, 1.0]]))
    jc_ct = JointCoordinates(0.0, 0.5, 1.0, 0.0, -23.0, 0.0)
    X = ratio_features(1.07, jc, jc_ct)
    assert X.shape == (2, len(FEATURES))
    np.testing.assert_allclose(X[1], [1.07, 60.0, 1.5, 8.0, 4.0, -2.0])


def _population(rng, n_subjects=5, n=60):
    """phi = phi_ct + a smooth function of the kinematics (same for every subject)."""
    X, y, sid = [], [], []
    for s in range(n_subjects):
        phi_ct = 1.0 + 0.02 * s
        fe = rng.uniform(0, 100, n)
        ier = 0.15 * fe + rng.normal(0, 2, n)
        ap = 0.05 * fe + rng.normal(0, 0.5, n)
        f = np.column_stack([np.full(n, phi_ct), fe, rng.normal(0, 1, n), ier, ap, rng.normal(0, 0.3, n)])
        X.append(f)
        y.append(phi_ct + 0.002 * fe + 0.003 * ier)
        sid.append(np.full(n, s))
    return np.vstack(X), np.concatenate(y), np.concatenate(sid)


def test_forest_fit_predict_and_loso():
    rng = np.random.default_rng(0)
    X, y, sid = _population(rng)
    m = RatioModel("ACL", n_estimators=30).fit(X, y)
    assert np.sqrt(np.mean((m.predict(X) - y) ** 2)) < 0.01
    assert np.isnan(m.predict(np.full((1, 6), np.nan))[0])
    pred, models = train_leave_one_subject_out(X, y, sid, n_estimators=30)
    assert set(models) == set(range(5))
    rms_rf = np.sqrt(np.mean((pred - y) ** 2))
    rms_const = np.sqrt(np.mean((X[:, 0] - y) ** 2))          # constant phi_ct
    assert rms_rf < 0.5 * rms_const
    # a subject's rows are predicted by a forest that never saw them
    test = sid == 3
    np.testing.assert_allclose(pred[test], models[3].predict(X[test]))
    with pytest.raises(RuntimeError):
        RatioModel().predict(X)


def test_flexion_polynomial_known_cubic():
    fl = np.linspace(0, 100, 40)
    v = 30.0 - 0.05 * fl + 4e-4 * fl ** 2 - 2e-6 * fl ** 3
    v[5] = np.nan
    p = fit_flexion_polynomial(fl, v, order=3)
    np.testing.assert_allclose(p.coeffs, [-2e-6, 4e-4, -0.05, 30.0], rtol=1e-6, atol=1e-9)
    assert p(50.0) == pytest.approx(30.0 - 2.5 + 1.0 - 0.25)
    assert p.rms < 1e-9 and p.flexion_range_deg == (0.0, 100.0)
    with pytest.raises(ValueError):
        fit_flexion_polynomial([1.0, 2.0], [1.0, 2.0])


def test_predict_lengths_wiring():
    """Forest trained on one knee's own (pose, phi) pairs predicts its L3D at new poses."""
    lig = {"ACL": (np.array([-10.0, 2.0, 11.0]), np.array([8.0, 0.0, -2.0])),
           "MCL": (np.array([2.0, 7.0, -38.0]), np.array([0.0, -10.0, -38.0]))}
    m = KneeModel("right", np.eye(4), np.eye(4), make_pose(np.eye(3), [0, -24.0, 0]), lig, {}, {})
    rng = np.random.default_rng(5)

    def poses(n):
        fe = rng.uniform(0, 100, n)
        a = np.column_stack([fe, rng.normal(0, 1, n), 0.15 * fe, 0.05 * fe, np.full(n, -24.0), np.zeros(n)])
        return relative_pose_from_joint(JointCoordinates.from_array(a), np.eye(4), np.eye(4), "right"), a

    T, a = poses(400)
    jc_ct = np.array([0, 0, 0, 0, -24.0, 0])
    feats = {n: ratio_features(m.phi_ct[n], a, jc_ct) for n in lig}
    models = train_ratio_models(feats, ligament_ratios(m, T), n_estimators=30)
    T2, _ = poses(20)
    pred = predict_ligament_lengths_mm(m, models, T2)
    truth = ligament_lengths_mm(m, T2)
    for n in lig:
        assert np.sqrt(np.mean((pred[n] - truth[n]) ** 2)) < 0.3
    one = predict_ligament_lengths_mm(m, models, T2[0])
    assert one["ACL"] == pytest.approx(pred["ACL"][0])


def _toy_model():
    lig = {"ACL": (np.array([-10.0, 2.0, 11.0]), np.array([8.0, 0.0, -2.0])),
           "PCL": (np.array([1.0, -3.0, -11.0]), np.array([-18.0, -11.0, 0.0])),
           "MCL": (np.array([2.0, 7.0, -38.0]), np.array([0.0, -10.0, -38.0]))}
    return KneeModel("right", np.eye(4), np.eye(4), make_pose(np.eye(3), [0, -24.0, 0]), lig, {}, {})


def test_default_ratio_model_shipped_training_set():
    rm = default_ratio_model()
    assert set(rm) == {"ACL", "PCL", "MCL"}
    X = np.array([[1.08, 0, 0, 0, 0, 0], [1.08, 60.0, 1.0, 10.0, 4.0, -0.5]])
    phi = rm["ACL"].predict(X)
    assert phi.shape == (2,)
    assert abs(phi[0] - 1.08) < 0.02          # at the CT pose phi ~ phi_CT
    assert np.all((phi > 1.0) & (phi < 1.5))
    assert default_ratio_model() is rm        # cached


def test_predicted_lengths_at_ct_and_constant_ratio():
    """At the CT pose the prediction is ~L_ref; without a ratio model it is phi_CT * L2D."""
    m = _toy_model()
    rm = default_ratio_model()
    at_ct = predict_ligament_lengths_mm(m, rm, m.T_femur_from_tibia_ct)
    for n in m.names:
        assert at_ct[n] == pytest.approx(m.ref_lengths_mm[n], rel=0.02)
    jc = JointCoordinates.from_array(np.array([[0, 0, 0, 0, -24.0, 0], [60.0, 1.0, 10.0, 3.0, -24.0, 0.5],
                                               [np.nan] * 6]))
    T = relative_pose_from_joint(jc, np.eye(4), np.eye(4), "right")
    const = predict_ligament_lengths_mm(m, None, T)
    L2 = ligament_lengths_2d_mm(m, T)
    for n in m.names:
        np.testing.assert_array_equal(const[n], m.phi_ct[n] * L2[n])
    assert np.isnan(const["ACL"][2]) and np.isnan(predict_ligament_lengths_mm(m, rm, T)["ACL"][2])
    partial = predict_ligament_lengths_mm(m, {"ACL": rm["ACL"]}, T)
    assert list(partial) == ["ACL"]


@pytest.mark.parametrize("with_forest", [True, False])
def test_mbmbt_targets_are_the_predictor(with_forest):
    """MbMBT's step-1 targets are predict_ligament_lengths_mm, column per ligament (bit for bit)."""
    m = _toy_model()
    rm = default_ratio_model() if with_forest else None
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 90, 7), rng.normal(0, 2, 7), rng.normal(0, 8, 7), rng.normal(0, 2, 7),
                         rng.normal(-24, 2, 7), rng.normal(0, 1, 7)])
    T = relative_pose_from_joint(JointCoordinates.from_array(a), np.eye(4), np.eye(4), "right")
    targets = predict_target_lengths(KneeTerms(m), rm, T)
    pred = predict_ligament_lengths_mm(m, rm, T)
    assert targets.shape == (7, 3)
    np.testing.assert_array_equal(targets, np.column_stack([pred[n] for n in m.names]))


def test_constant_ratio_for_the_template_declared_ligaments():
    """Ligaments the template lists as ratio_constant return phi_CT exactly; the others are forests."""
    import tomllib

    from core.knee.ratio_model import ConstantRatio, RatioModel
    from core.knee.template import TEMPLATE_DIR
    declared = tomllib.loads((TEMPLATE_DIR / "template.toml").read_text())["ratio_constant"]
    rm = default_ratio_model()
    X = np.array([[1.031, 0, 0, 0, 0, 0], [1.031, 70.0, 2.0, 12.0, 5.0, -1.0], [np.nan] * 6])
    for n in rm:
        if n in declared:
            assert isinstance(rm[n], ConstantRatio)
            out = rm[n].predict(X)
            assert out[:2].tolist() == [1.031, 1.031] and np.isnan(out[2])
        else:
            assert isinstance(rm[n], RatioModel)
