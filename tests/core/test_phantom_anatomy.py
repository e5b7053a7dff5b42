"""Mesh phantom without the "inverse crime": radiographs from a finer anatomy than the trial's CT."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from core.phantom import make_setup
from core.phantom.mesh_knee import AIR_HU, ct_blur, make_mesh_knee
from core.phantom.xray import line_integrals
from core.geometry.volume import hu_to_mu_per_mm


def _bones():
    """A capsule 'femur' (long axis y, 120 mm) above a box 'tibia', tilted in the mesh frame."""
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_euler("xyz", [15.0, -5.0, 25.0], degrees=True).as_matrix()
    T0[:3, 3] = [10.0, -20.0, 300.0]
    cap = trimesh.creation.capsule(height=120.0, radius=12.0, count=[32, 32])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -90.0, degrees=True).as_matrix()
    T[:3, 3] = [0.0, 8.0 + 12.0 + 60.0, 0.0]
    cap.apply_transform(T0 @ T)
    box = trimesh.creation.box(extents=[40.0, 30.0, 50.0])
    Tb = np.eye(4)
    Tb[:3, 3] = [0.0, -17.0, 0.0]
    box.apply_transform(T0 @ Tb)
    acs = {"femur": T0 @ np.array([[1, 0, 0, 0], [0, 1, 0, 8.0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
           "tibia": T0 @ np.array([[1, 0, 0, 0], [0, 1, 0, -2.0], [0, 0, 1, 0], [0, 0, 0, 1.0]])}
    return {"femur": cap, "tibia": box}, acs


@pytest.fixture(scope="module")
def knees():
    bones, acs = _bones()
    plain = make_mesh_knee(dict(bones), 1.0, acs=acs, seed=3)
    anat = make_mesh_knee(dict(bones), 1.0, acs=acs, seed=3, anatomy_voxel_mm=0.5, anatomy_crop_mm=60.0,
                          ct_blur_sigma_vox=0.6)
    return plain, anat


def _mass(vol):
    """Integral of the bone's attenuation above air (1/mm * mm^3)."""
    return float(np.sum(hu_to_mu_per_mm(vol.voxels_hu)) * np.prod(vol.spacing_mm))


def test_default_has_no_anatomy(knees):
    plain, _ = knees
    assert plain.anatomy_volumes == {} and "anatomy_voxel_mm" not in plain.params


def test_anatomy_is_finer_cropped_and_ct_is_blurred(knees):
    plain, anat = knees
    for b in ("femur", "tibia"):
        a, c = anat.anatomy_volumes[b], anat.volumes[b]
        assert np.allclose(a.spacing_mm, 0.5) and np.allclose(c.spacing_mm, 1.0)
        # same random draws for the CT grid: the CT is the plain one, blurred (mass kept)
        assert c.shape == plain.volumes[b].shape
        assert np.allclose(c.voxels_hu, ct_blur(plain.volumes[b].voxels_hu, 0.6), atol=1e-3)
        assert abs(_mass(c) - _mass(plain.volumes[b])) < 2e-3 * _mass(plain.volumes[b])
        assert c.mask.sum() > plain.volumes[b].mask.sum()        # the blurred rim is kept in the mask
    # the femur (136 mm capsule from y = 8) is cropped to |y| <= 60 mm + margin in the anatomy
    ext_a = np.array(anat.anatomy_volumes["femur"].shape) * 0.5
    ext_c = np.array(anat.volumes["femur"].shape) * 1.0
    assert ext_a.max() < 0.8 * ext_c.max()
    # the tibia is not cropped: same bone, same attenuation mass within partial-volume error
    assert abs(_mass(anat.anatomy_volumes["tibia"]) - _mass(anat.volumes["tibia"])) < 0.02 * _mass(anat.volumes["tibia"])


def test_anatomy_texture_follows_the_ct(knees):
    _, anat = knees
    a, c = anat.anatomy_volumes["tibia"], anat.volumes["tibia"]
    # anatomy voxel centres -> CT voxel indices; compare the interior (cancellous) HU
    ijk = np.indices(a.shape).reshape(3, -1).T
    p = ijk @ a.T_model_from_voxel[:3, :3].T + a.T_model_from_voxel[:3, 3]
    q = np.rint(p @ c.T_voxel_from_model[:3, :3].T + c.T_voxel_from_model[:3, 3]).astype(int)
    ok = np.all((q >= 0) & (q < np.array(c.shape)), axis=1)
    ha, hc = a.voxels_hu.reshape(-1)[ok], c.voxels_hu[tuple(q[ok].T)]
    inner = (ha > 100) & (ha < 700) & (hc > 100) & (hc < 700)
    assert inner.sum() > 1000
    assert np.corrcoef(ha[inner], hc[inner])[0, 1] > 0.5


def test_radiographs_use_the_anatomy(knees):
    plain, anat = knees
    cam = make_setup("ml", image_size_px=48).cameras[0]
    world_at = np.eye(4)
    world_at[:3, 3] = cam.source_world_mm + 800.0 * np.asarray(cam.optical_axis_world)
    poses = {"tibia": world_at}            # the uncropped bone
    li = line_integrals(anat, poses, cam, np.random.default_rng(0), supersample=1, soft_tissue=False)
    li_ct = line_integrals(plain, poses, cam, np.random.default_rng(0), supersample=1, soft_tissue=False)
    assert li.max() > 0.5 and li_ct.max() > 0.5
    assert not np.allclose(li, li_ct)
    # the same bone seen through its finer anatomy (not the blurred CT): the same attenuation
    # (within the cortex discretisation of a 1 mm CT grid: ~7 % on this small box)
    assert abs(li.sum() - li_ct.sum()) < 0.1 * li_ct.sum()
