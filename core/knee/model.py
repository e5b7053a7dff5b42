"""Personalised tibiofemoral knee model (MbMBT paper §2.2): ligaments and contact.

A :class:`KneeModel` holds, per subject and in the bones' **model** frames (mm):

* ``ligaments``: ``{'ACL'|'PCL'|'MCL': (pt_femur_mm (3,), pt_tibia_mm (3,))}``
  (deep MCL), transferred from the template (:func:`load_template`) or given;
* ``tori``: ``{'medial'|'lateral': Torus}`` condyle tori in the femur frame;
* ``tubes``: ``{'medial'|'lateral': Tube}`` plateau tubes in the tibia frame, axes
  through the contact-sphere centres at the CT pose;
* ``T_femur_from_facs``, ``T_tibia_from_tacs`` (ACS), ``side``, the CT
  (reference, extended) relative pose ``T_femur_from_tibia_ct``, and at that
  pose ``phi_ct`` (L3D / L2D) and ``ref_lengths_mm`` (L3D) per ligament.

The evaluation functions (:func:`ligament_lengths_mm`,
:func:`ligament_lengths_2d_mm`, :func:`ligament_ratios`, :func:`contact_shifts`)
are plain numpy on a few points, vectorised over (N, 4, 4) stacks of
``T_femur_from_tibia``; one pose costs tens of microseconds, so the inner Brent
loop of MbMBT can call them thousands of times per instant. Definitions of L2D
(femoral ACS x–y plane), S and S_V: :mod:`core.knee.ligaments`,
:mod:`core.knee.contact`.

:func:`knee_model_for_trial` is the one way the run time builds a trial's model
(MbMBT, the kinematics/ligament exports and the GUI display all call it, so they
use the same endpoints); :func:`predict_ligament_lengths_mm` gives MbMBT's
target lengths from the ratio model (:mod:`core.knee.ratio_model`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.knee.anatomy import femur_acs, tibia_acs, trial_acs
from core.knee.contact import (
    COMPARTMENTS,
    Torus,
    Tube,
    condyle_points,
    contact_sphere_centres,
    fit_torus,
    fit_tube,
    plateau_points,
    tube_offsets,
)
from core.knee.kinematics import (
    grood_suntay,
    joint_from_relative_pose,
    relative_acs_pose,
)
from core.knee.ligaments import (
    LIGAMENTS,
    lengths_2d_mm,
    lengths_3d_mm,
    load_ligament_endpoints,
    save_ligament_endpoints,
    transfer_endpoints,
)
from core.knee.ratio_model import (
    RatioModel,
    RatioModelSet,
    default_ratio_model,
    fit_flexion_polynomial,
    ratio_features,
    train_leave_one_subject_out,
)
from core.knee.template import TEMPLATE_DIR, KneeTemplate, load_template

__all__ = ["KneeModel", "KneeTemplate", "build_knee_model", "load_template", "ligament_lengths_mm",
           "ligament_lengths_2d_mm", "ligament_ratios", "contact_shifts", "contact_spheres_tibia",
           "LIGAMENTS", "COMPARTMENTS", "Torus", "Tube", "save_ligament_endpoints",
           "load_ligament_endpoints", "TEMPLATE_DIR", "knee_model_for_trial", "ENDPOINTS_FILE",
           "RatioModel", "RatioModelSet", "default_ratio_model", "fit_flexion_polynomial",
           "predict_ligament_lengths_mm", "train_leave_one_subject_out"]

#: Per-subject endpoint file looked for beside a trial's trial.toml (editable; see
#: :func:`knee_model_for_trial`).
ENDPOINTS_FILE = "ligament_endpoints.csv"

#: The generic template (``template.toml``, bone meshes, ``ligament_endpoints.csv``):
#: :mod:`core.knee.template` (re-exported here with the ratio-model names).


@dataclass
class KneeModel:
    """Per-subject knee model (module docstring). Edit endpoints with :meth:`with_ligaments`."""

    side: str
    T_femur_from_facs: np.ndarray
    T_tibia_from_tacs: np.ndarray
    T_femur_from_tibia_ct: np.ndarray
    ligaments: dict
    tori: dict
    tubes: dict
    phi_ct: dict = field(default_factory=dict)
    ref_lengths_mm: dict = field(default_factory=dict)

    def __post_init__(self):
        self._refresh()

    def _refresh(self):
        self.names = tuple(self.ligaments)
        self._pf = np.array([np.asarray(self.ligaments[n][0], float) for n in self.names]).reshape(-1, 3)
        self._pt = np.array([np.asarray(self.ligaments[n][1], float) for n in self.names]).reshape(-1, 3)
        self._up_t = np.asarray(self.T_tibia_from_tacs, float)[:3, 1].copy()
        if self.names:
            L3 = lengths_3d_mm(self._pf, self._pt, self.T_femur_from_tibia_ct)
            L2 = lengths_2d_mm(self._pf, self._pt, self.T_femur_from_tibia_ct, self.T_femur_from_facs)
            self.ref_lengths_mm = {n: float(L3[i]) for i, n in enumerate(self.names)}
            self.phi_ct = {n: float(L3[i] / L2[i]) for i, n in enumerate(self.names)}

    @property
    def T_femur_from_acs(self) -> np.ndarray:
        """Alias of ``T_femur_from_facs``."""
        return self.T_femur_from_facs

    @property
    def T_tibia_from_acs(self) -> np.ndarray:
        """Alias of ``T_tibia_from_tacs``."""
        return self.T_tibia_from_tacs

    def with_ligaments(self, ligaments: dict) -> "KneeModel":
        """A copy with new endpoints (phi_ct and reference lengths recomputed)."""
        return KneeModel(self.side, self.T_femur_from_facs, self.T_tibia_from_tacs,
                         self.T_femur_from_tibia_ct, dict(ligaments), self.tori, self.tubes)


def _as_dict(names, arr):
    arr = np.asarray(arr)
    if arr.ndim == 1:
        return {n: float(arr[i]) for i, n in enumerate(names)}
    return {n: arr[:, i] for i, n in enumerate(names)}


def ligament_lengths_mm(model: KneeModel, T_femur_from_tibia) -> dict:
    """L3D per ligament: ``{name: float}`` for a (4, 4) pose, ``{name: (N,)}`` for (N, 4, 4)."""
    return _as_dict(model.names, lengths_3d_mm(model._pf, model._pt, T_femur_from_tibia))


def ligament_lengths_2d_mm(model: KneeModel, T_femur_from_tibia) -> dict:
    """L2D per ligament: projection on the femoral ACS x–y (mid-sagittal) plane; shapes as L3D."""
    return _as_dict(model.names, lengths_2d_mm(model._pf, model._pt, T_femur_from_tibia,
                                               model.T_femur_from_facs))


def ligament_ratios(model: KneeModel, T_femur_from_tibia) -> dict:
    """phi = L3D / L2D per ligament at the given poses."""
    L3 = lengths_3d_mm(model._pf, model._pt, T_femur_from_tibia)
    L2 = lengths_2d_mm(model._pf, model._pt, T_femur_from_tibia, model.T_femur_from_facs)
    return _as_dict(model.names, L3 / L2)


def contact_spheres_tibia(model: KneeModel, T_femur_from_tibia) -> dict:
    """Contact-sphere centres in the tibia frame: ``{compartment: (3,) or (N, 3)}`` (mm)."""
    T_femur_from_tibia = np.asarray(T_femur_from_tibia, float)
    R = T_femur_from_tibia[..., :3, :3]
    t = T_femur_from_tibia[..., :3, 3]
    out = {}
    for comp, tor in model.tori.items():
        pts_femur_mm = contact_sphere_centres(tor, T_femur_from_tibia, model._up_t)
        out[comp] = np.einsum("...ji,...j->...i", R, pts_femur_mm - t)      # R^T (c - t)
    return out


def contact_shifts(model: KneeModel, T_femur_from_tibia) -> dict:
    """``{compartment: (S_mm, S_V_mm)}`` at the given relative poses (floats or (N,) arrays).

    S = distance of the contact-sphere centre from the plateau tube's axis; S_V =
    its component along the tibial long axis (+ proximal). Both 0 at the CT pose.
    """
    cs = contact_spheres_tibia(model, T_femur_from_tibia)
    out = {}
    for comp, c in cs.items():
        S, SV = tube_offsets(model.tubes[comp], c, model._up_t)
        out[comp] = (S if np.ndim(S) else float(S), SV if np.ndim(SV) else float(SV))
    return out


# ----------------------------------------------------------------------------- build

def _tube_for(tibia_mesh, T_tibia_from_tacs, side, comp, pt_ct_tibia_mm):
    """Tube fitted to the compartment's dish around the CT contact point; axis through it."""
    T_tibia_from_tacs = np.asarray(T_tibia_from_tacs, float)
    x_t = T_tibia_from_tacs[:3, 0]
    try:
        pts_tibia_mm = plateau_points(tibia_mesh, T_tibia_from_tacs, side, comp)
    except InputError:
        pts_tibia_mm = np.empty((0, 3))
    pts_tacs_mm = (pts_tibia_mm - T_tibia_from_tacs[:3, 3]) @ T_tibia_from_tacs[:3, :3]
    pt_ct_tacs_mm = (pt_ct_tibia_mm - T_tibia_from_tacs[:3, 3]) @ T_tibia_from_tacs[:3, :3]
    near = ((np.abs(pts_tacs_mm[:, 0] - pt_ct_tacs_mm[0]) < 15.0)
            & (np.abs(pts_tacs_mm[:, 2] - pt_ct_tacs_mm[2]) < 12.0))
    Q = pts_tibia_mm[near]
    axis, radius, rms = x_t, float("nan"), float("nan")
    if len(Q) >= 30:
        r0 = float(np.median(np.linalg.norm((Q - pt_ct_tibia_mm) - ((Q - pt_ct_tibia_mm) @ x_t)[:, None] * x_t,
                                            axis=1)))
        tube = fit_tube(Q, axis0=x_t, point0=pt_ct_tibia_mm, radius0=r0)
        if abs(tube.axis @ x_t) > np.cos(np.radians(25.0)) and tube.radius_mm < 200.0:
            axis, radius, rms = tube.axis, tube.radius_mm, tube.rms_mm
    return Tube(np.asarray(pt_ct_tibia_mm, float).copy(), axis, radius, rms)


def build_knee_model(femur_mesh, tibia_mesh, side: str, T_femur_from_tibia_ct, *, template=None,
                     T_femur_from_facs=None, T_tibia_from_tacs=None, ligaments: dict | None = None
                     ) -> KneeModel:
    """Build a subject's knee model from the two bone surfaces.

    Parameters
    ----------
    femur_mesh, tibia_mesh : trimesh.Trimesh in their model frames (mm).
    side : 'right' | 'left'.
    T_femur_from_tibia_ct : (4, 4) relative pose at the CT scan (reference, extended);
        identity when both meshes are in the same CT frame.
    template : :class:`KneeTemplate` to transfer endpoints from (default
        :func:`load_template`); ignored when ``ligaments`` is given.
    T_femur_from_facs, T_tibia_from_tacs : ACS (default: automatic, :mod:`core.knee.anatomy`).
    ligaments : ``{name: (pt_femur_mm, pt_tibia_mm)}`` to use as they are (e.g. from
        :func:`load_ligament_endpoints`).

    Returns
    -------
    KneeModel
    """
    side = "right" if str(side).lower().startswith("r") else "left"
    T_femur_from_facs = (femur_acs(femur_mesh, side) if T_femur_from_facs is None
                         else np.asarray(T_femur_from_facs, float))
    T_tibia_from_tacs = (tibia_acs(tibia_mesh, side) if T_tibia_from_tacs is None
                         else np.asarray(T_tibia_from_tacs, float))
    T_femur_from_tibia_ct = np.asarray(T_femur_from_tibia_ct, float)
    tori = {}
    for comp in COMPARTMENTS:
        pts_femur_mm = condyle_points(femur_mesh, T_femur_from_facs, side, comp)
        zc = float(np.median((pts_femur_mm - T_femur_from_facs[:3, 3]) @ T_femur_from_facs[:3, 2]))
        tori[comp] = fit_torus(pts_femur_mm, axis0=T_femur_from_facs[:3, 2],
                               centre0=T_femur_from_facs[:3, 3] + zc * T_femur_from_facs[:3, 2])
    up_t = T_tibia_from_tacs[:3, 1]
    tubes = {}
    T_tibia_from_femur_ct = np.linalg.inv(T_femur_from_tibia_ct)
    for comp, tor in tori.items():
        pt_femur_mm = contact_sphere_centres(tor, T_femur_from_tibia_ct, up_t)
        pt_tibia_mm = T_tibia_from_femur_ct[:3, :3] @ pt_femur_mm + T_tibia_from_femur_ct[:3, 3]
        tubes[comp] = _tube_for(tibia_mesh, T_tibia_from_tacs, side, comp, pt_tibia_mm)
    if ligaments is None:
        tpl = template or load_template(side)
        names = [n for n in LIGAMENTS if n in tpl.ligaments]
        pts_femur_mm = transfer_endpoints(tpl.femur_mesh, np.array([tpl.ligaments[n][0] for n in names]),
                                          tpl.T_femur_from_facs, femur_mesh, T_femur_from_facs)
        pts_tibia_mm = transfer_endpoints(tpl.tibia_mesh, np.array([tpl.ligaments[n][1] for n in names]),
                                          tpl.T_tibia_from_tacs, tibia_mesh, T_tibia_from_tacs)
        ligaments = {n: (pts_femur_mm[i], pts_tibia_mm[i]) for i, n in enumerate(names)}
    ligaments = {n: (np.asarray(a, float).reshape(3), np.asarray(b, float).reshape(3))
                 for n, (a, b) in ligaments.items()}
    return KneeModel(side, T_femur_from_facs, T_tibia_from_tacs, T_femur_from_tibia_ct, ligaments, tori, tubes)


def knee_model_for_trial(trial, *, T_femur_from_tibia_ct=None, endpoints=None, acs: dict | None = None,
                         template=None) -> KneeModel:
    """The knee model of a trial's femur and tibia: the one service MbMBT, the exports and the GUI use.

    Parameters
    ----------
    trial : core.io.trial.Trial with bones 'femur' and 'tibia' (meshes in their model frames, mm).
    T_femur_from_tibia_ct : (4, 4) CT (reference) relative pose; default identity (both
        meshes in the CT scanner frame, as the trial format's model frames are), checked
        for plausibility (tibial origin 5–60 mm below the femoral one, |flexion| < 60°).
        The exports and the GUI pass :func:`core.knee.export.reference_pose_for`.
    endpoints : ligament endpoints ``{name: (pt_femur_mm, pt_tibia_mm)}``, or a CSV path;
        default the per-subject file :data:`ENDPOINTS_FILE` beside trial.toml when it
        exists, else the template transfer.
    acs : optional ``{'femur': T_femur_from_facs, 'tibia': T_tibia_from_tacs}`` overriding
        the automatic frames (either or both).
    template : :class:`KneeTemplate` (default :func:`load_template` of the trial's side).

    Returns
    -------
    KneeModel
    """
    side = trial.side
    femur_mesh, tibia_mesh = trial.load_mesh("femur"), trial.load_mesh("tibia")
    T_femur_from_facs, T_tibia_from_tacs = trial_acs(trial, acs)
    if T_femur_from_tibia_ct is None:
        T_femur_from_tibia_ct = np.eye(4)
        jc = grood_suntay(np.eye(4), np.eye(4), T_femur_from_facs, T_tibia_from_tacs, side)
        if not (-60.0 < jc.proximal_mm < -5.0 and abs(jc.flexion_deg) < 60.0):
            raise InputError(f"{trial.path}: the femur and tibia meshes do not look like one CT scan "
                             f"(tibial origin {jc.proximal_mm:.1f} mm along the tibial axis, flexion "
                             f"{jc.flexion_deg:.1f} deg at the identity pose); give T_femur_from_tibia_ct")
    if endpoints is None:
        per_subject = Path(trial.root) / ENDPOINTS_FILE
        if per_subject.is_file():
            endpoints = per_subject
    if endpoints is not None and not isinstance(endpoints, dict):
        endpoints = load_ligament_endpoints(endpoints)
    return build_knee_model(femur_mesh, tibia_mesh, side, T_femur_from_tibia_ct, template=template,
                            T_femur_from_facs=T_femur_from_facs, T_tibia_from_tacs=T_tibia_from_tacs,
                            ligaments=endpoints)


# ----------------------------------------------------------------------------- predicted lengths

def predict_ligament_lengths_mm(model: KneeModel, ratio_models, T_femur_from_tibia) -> dict:
    """Model-predicted 3-D lengths ``L3D* = phi_pred * L2D`` (MbMBT step 1 -> targets).

    Parameters
    ----------
    model : the subject's :class:`KneeModel`.
    ratio_models : ``{name: RatioModel}`` trained on other subjects (e.g.
        :func:`default_ratio_model`); ligaments without one are left out. None:
        constant ratio ``phi = phi_ct`` for every ligament.
    T_femur_from_tibia : (4, 4) or (N, 4, 4) relative poses in the model frames (e.g.
        single-body tracking); NaN poses give NaN lengths.

    Returns
    -------
    ``{name: float or (N,)}`` (mm), in ``model.names`` order.
    """
    T_femur_from_tibia = np.asarray(T_femur_from_tibia, float)
    single = T_femur_from_tibia.ndim == 2
    T_femur_from_tibia = T_femur_from_tibia.reshape(-1, 4, 4)
    L2 = ligament_lengths_2d_mm(model, T_femur_from_tibia)
    if ratio_models is not None:
        jc = joint_from_relative_pose(relative_acs_pose(T_femur_from_tibia, model.T_femur_from_facs,
                                                        model.T_tibia_from_tacs), model.side)
        jc_ct = joint_from_relative_pose(relative_acs_pose(model.T_femur_from_tibia_ct[None], model.T_femur_from_facs,
                                                           model.T_tibia_from_tacs), model.side)
    out = {}
    for n in model.names:
        if ratio_models is None:
            phi = np.full(len(T_femur_from_tibia), model.phi_ct[n])
        elif n in ratio_models:
            phi = ratio_models[n].predict(ratio_features(model.phi_ct[n], jc, jc_ct))
        else:
            continue
        L = phi * L2[n]
        out[n] = float(L[0]) if single else L
    return out
