"""Built-in phantom: a procedural right (or left) knee, its motion, cameras and simulated fluoroscopy.

* :mod:`core.phantom.shapes` — :class:`KneeShape` parameters, :func:`make_knee` -> :class:`Knee`
  (CT volumes, closed meshes, ligament attachments, geometry truths; each bone built in its
  anatomical frame: +x anterior, +y proximal, +z to the subject's right).
* :mod:`core.phantom.motion` — planted Grood-Suntay kinematics (:func:`make_motion`).
* :mod:`core.phantom.setups` — 'ml', 'biplane', 'interleaved' camera set-ups.
* :mod:`core.phantom.xray` — :func:`simulate_radiograph` (not the registration's DRR).
* :mod:`core.phantom.mesh_knee` — :func:`make_mesh_knee` -> :class:`MeshKnee` (the knee from real
  bone meshes: CT sub-volumes made from the surfaces; anatomical frames from :mod:`core.knee.anatomy`).
* :mod:`core.phantom.writer` — :func:`write_phantom` (trial folder + truth + init).
"""
from core.phantom.mesh_knee import MeshKnee, find_bone_files, make_mesh_knee
from core.phantom.motion import MOTIONS, Motion, make_motion, relative_pose, walker_internal_rotation_deg
from core.phantom.setups import VIEWS, CameraSetup, look_at_camera, make_setup
from core.phantom.shapes import (AIR_HU, BONES, CORTICAL_HU, SURFACE_HU, Knee, KneeShape, make_knee,
                                 neutral_proximal_mm)
from core.phantom.writer import PhantomResult, write_phantom
from core.phantom.xray import REALISM_PRESETS, line_integrals, realism_options, simulate_radiograph

__all__ = ["KneeShape", "Knee", "make_knee", "neutral_proximal_mm", "BONES", "AIR_HU", "CORTICAL_HU",
           "SURFACE_HU", "Motion", "make_motion", "relative_pose", "walker_internal_rotation_deg", "MOTIONS",
           "CameraSetup", "make_setup", "look_at_camera", "VIEWS", "simulate_radiograph", "line_integrals",
           "PhantomResult", "write_phantom", "MeshKnee", "make_mesh_knee", "find_bone_files",
           "realism_options", "REALISM_PRESETS"]
