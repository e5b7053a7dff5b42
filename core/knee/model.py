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
"""
from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.knee.contact import (COMPARTMENTS, Torus, Tube, condyle_points,
                                    contact_sphere_centres, fit_torus, fit_tube, plateau_points,
                                    tube_offsets)
from core.knee.ligaments import (LIGAMENTS, lengths_2d_mm, lengths_3d_mm, load_ligament_endpoints,
                                      save_ligament_endpoints, transfer_endpoints)
from core.knee.ratio_model import (RatioModel, RatioModelSet, default_ratio_model, fit_flexion_polynomial,
                                        predict_ligament_lengths_mm, train_leave_one_subject_out)

__all__ = ["KneeModel", "KneeTemplate", "build_knee_model", "load_template", "ligament_lengths_mm",
           "ligament_lengths_2d_mm", "ligament_ratios", "contact_shifts", "contact_spheres_tibia",
           "LIGAMENTS", "COMPARTMENTS", "Torus", "Tube", "save_ligament_endpoints",
           "load_ligament_endpoints", "TEMPLATE_DIR", "knee_model_for_trial", "ENDPOINTS_FILE",
           "RatioModel", "RatioModelSet", "default_ratio_model", "fit_flexion_polynomial",
           "predict_ligament_lengths_mm", "train_leave_one_subject_out"]

#: Per-subject endpoint file looked for beside a trial's trial.toml (editable; see
#: :func:`knee_model_for_trial`).
ENDPOINTS_FILE = "ligament_endpoints.csv"

#: Folder of the generic template (``template.toml`` + ``ligament_endpoints.csv``).
TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "resources" / "knee_template"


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
    T = np.asarray(T_femur_from_tibia, float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = {}
    for comp, tor in model.tori.items():
        cf = contact_sphere_centres(tor, T, model._up_t)
        out[comp] = np.einsum("...ji,...j->...i", R, cf - t)      # R^T (c - t)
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


# ----------------------------------------------------------------------------- template

@dataclass
class KneeTemplate:
    """Generic bones carrying known ligament endpoints (model frames, mm)."""

    femur_mesh: object
    tibia_mesh: object
    side: str
    ligaments: dict
    T_femur_from_facs: np.ndarray
    T_tibia_from_tacs: np.ndarray


@functools.lru_cache(maxsize=4)
def _template_cached(folder: str, side: str) -> KneeTemplate:
    from core.knee.anatomy import femur_acs, tibia_acs
    from core.phantom.shapes import KneeShape, make_knee

    d = Path(folder)
    toml_path = d / "template.toml"
    if not toml_path.is_file():
        raise InputError(f"{toml_path}: knee template description not found")
    doc = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    shape = KneeShape(**doc.get("shape", {}))
    knee = make_knee(shape, voxel_size_mm=float(doc.get("voxel_size_mm", 1.5)), side="right")
    lig = load_ligament_endpoints(d / "ligament_endpoints.csv")
    fm, tm = knee.meshes["femur"].copy(), knee.meshes["tibia"].copy()
    if side == "left":   # mirror image in z (the phantom's convention for a left knee)
        M = np.diag([1.0, 1.0, -1.0, 1.0])
        fm.apply_transform(M)
        tm.apply_transform(M)
        lig = {n: (pf * [1, 1, -1], pt * [1, 1, -1]) for n, (pf, pt) in lig.items()}
    return KneeTemplate(fm, tm, side, lig, femur_acs(fm, side), tibia_acs(tm, side))


def load_template(side: str = "right", folder=None) -> KneeTemplate:
    """The generic template knee (cached): the phantom bones of ``template.toml`` + endpoints CSV.

    A left template is the mirror image (in z) of the right one.
    """
    side = "right" if str(side).lower().startswith("r") else "left"
    return _template_cached(str(folder or TEMPLATE_DIR), side)


# ----------------------------------------------------------------------------- build

def _tube_for(tibia_mesh, T_tibia_from_tacs, side, comp, p_ct_tibia):
    """Tube fitted to the compartment's dish around the CT contact point; axis through p_ct."""
    T = np.asarray(T_tibia_from_tacs, float)
    x_t = T[:3, 0]
    try:
        Q = plateau_points(tibia_mesh, T, side, comp)
    except InputError:
        Q = np.empty((0, 3))
    q_acs = (Q - T[:3, 3]) @ T[:3, :3]
    p_acs = (p_ct_tibia - T[:3, 3]) @ T[:3, :3]
    near = (np.abs(q_acs[:, 0] - p_acs[0]) < 15.0) & (np.abs(q_acs[:, 2] - p_acs[2]) < 12.0)
    Q = Q[near]
    axis, radius, rms = x_t, float("nan"), float("nan")
    if len(Q) >= 30:
        r0 = float(np.median(np.linalg.norm((Q - p_ct_tibia) - ((Q - p_ct_tibia) @ x_t)[:, None] * x_t, axis=1)))
        tube = fit_tube(Q, axis0=x_t, point0=p_ct_tibia, radius0=r0)
        if abs(tube.axis @ x_t) > np.cos(np.radians(25.0)) and tube.radius_mm < 200.0:
            axis, radius, rms = tube.axis, tube.radius_mm, tube.rms_mm
    return Tube(np.asarray(p_ct_tibia, float).copy(), axis, radius, rms)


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
    from core.knee.anatomy import femur_acs, tibia_acs

    side = "right" if str(side).lower().startswith("r") else "left"
    Tfa = femur_acs(femur_mesh, side) if T_femur_from_facs is None else np.asarray(T_femur_from_facs, float)
    Tta = tibia_acs(tibia_mesh, side) if T_tibia_from_tacs is None else np.asarray(T_tibia_from_tacs, float)
    T_ct = np.asarray(T_femur_from_tibia_ct, float)
    tori = {}
    for comp in COMPARTMENTS:
        P = condyle_points(femur_mesh, Tfa, side, comp)
        zc = float(np.median((P - Tfa[:3, 3]) @ Tfa[:3, 2]))
        tori[comp] = fit_torus(P, axis0=Tfa[:3, 2], centre0=Tfa[:3, 3] + zc * Tfa[:3, 2])
    up_t = Tta[:3, 1]
    tubes = {}
    Ti = np.linalg.inv(T_ct)
    for comp, tor in tori.items():
        cf = contact_sphere_centres(tor, T_ct, up_t)
        ct = Ti[:3, :3] @ cf + Ti[:3, 3]
        tubes[comp] = _tube_for(tibia_mesh, Tta, side, comp, ct)
    if ligaments is None:
        tpl = template or load_template(side)
        names = [n for n in LIGAMENTS if n in tpl.ligaments]
        pf = transfer_endpoints(tpl.femur_mesh, np.array([tpl.ligaments[n][0] for n in names]),
                                tpl.T_femur_from_facs, femur_mesh, Tfa)
        pt = transfer_endpoints(tpl.tibia_mesh, np.array([tpl.ligaments[n][1] for n in names]),
                                tpl.T_tibia_from_tacs, tibia_mesh, Tta)
        ligaments = {n: (pf[i], pt[i]) for i, n in enumerate(names)}
    ligaments = {n: (np.asarray(a, float).reshape(3), np.asarray(b, float).reshape(3))
                 for n, (a, b) in ligaments.items()}
    return KneeModel(side, Tfa, Tta, T_ct, ligaments, tori, tubes)


def knee_model_for_trial(trial, *, T_femur_from_tibia_ct=None, endpoints=None, acs: dict | None = None,
                         template=None) -> KneeModel:
    """The knee model of a trial's femur and tibia (meshes from :mod:`core.io.trial`).

    Parameters
    ----------
    trial : core.io.trial.Trial with bones 'femur' and 'tibia'.
    T_femur_from_tibia_ct : CT relative pose; default identity (both meshes in the
        CT scanner frame, as the trial format's model frames are), checked for
        plausibility (tibial origin 5–60 mm below the femoral one, |flexion| < 60°).
    endpoints : ligament endpoints ``{name: (pf, pt)}``, or a CSV path; default the
        per-subject file ``ligament_endpoints.csv`` beside trial.toml when it
        exists, else the template transfer.
    acs : optional ``{'femur': T_model_from_acs, 'tibia': ...}`` overriding the automatic frames.
    template : :class:`KneeTemplate` (default :func:`load_template` of the trial's side).
    """
    from core.knee.anatomy import trial_acs
    from core.knee.kinematics import grood_suntay

    side = trial.side
    fm, tm = trial.load_mesh("femur"), trial.load_mesh("tibia")
    Tfa, Tta = trial_acs(trial, acs)
    if T_femur_from_tibia_ct is None:
        T_femur_from_tibia_ct = np.eye(4)
        jc = grood_suntay(np.eye(4), np.eye(4), Tfa, Tta, side)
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
    return build_knee_model(fm, tm, side, T_femur_from_tibia_ct, template=template,
                            T_femur_from_facs=Tfa, T_tibia_from_tacs=Tta, ligaments=endpoints)
