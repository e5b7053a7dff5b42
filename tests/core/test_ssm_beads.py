"""Lead beads: planted beads are triangulated within 0.1 mm, pairs co-registered, bad input refused."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError
from core.geometry.transforms import perturb_about
from core.phantom.setups import look_at_camera
from core.ssm.beads import co_register, detect_beads, pair_beads, read_bead_csv, triangulate

BEADS_MM = np.array([[20.0, 40.0, 35.0], [-25.0, 30.0, 30.0], [30.0, -35.0, 25.0], [-20.0, -45.0, -30.0],
                     [5.0, 10.0, 45.0], [35.0, 5.0, -25.0]])


def _cams(size=256):
    t = np.zeros(3)
    return [look_at_camera(t + 1000.0 * np.array([np.sin(np.deg2rad(a)), 0.03, np.cos(np.deg2rad(a))]), t,
                           image_size_px=size, fov_at_target_mm=180.0, name=f"cam{i}")
            for i, a in enumerate((0.0, 90.0))]


def _bead_image(cam, pts_mm, rng, radius_mm=1.0, noise=0.01):
    """Radiograph (bone-like background, dark beads): analytic line integrals of lead spheres."""
    H, W = cam.height_px, cam.width_px
    ss = 4
    v, u = np.mgrid[0:H * ss, 0:W * ss]
    uu, vv = (u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5
    L = 0.6 * np.exp(-(((uu - W / 2) / (W / 4)) ** 2 + ((vv - H / 2) / (H / 3)) ** 2))   # a smooth "bone"
    f_px = cam.K[0, 0]
    for p in pts_mm:
        (pu, pv), = cam.project(p[None])
        z = cam.to_cam(p[None])[0, 2]
        r_px = radius_mm * f_px / z
        rho2 = ((uu - pu) ** 2 + (vv - pv) ** 2) / r_px ** 2
        L = L + 3.0 * np.sqrt(np.clip(1.0 - rho2, 0.0, None))
    img = np.exp(-L).reshape(H, ss, W, ss).mean((1, 3))
    return (img + rng.normal(0, noise, img.shape)).astype(np.float32)


def test_triangulation_of_planted_projections_is_exact():
    cams = _cams()
    for X in BEADS_MM:
        P, r = triangulate(cams, [c.project(X[None])[0] for c in cams])
        assert np.linalg.norm(P - X) < 1e-6 and r < 1e-6


def test_detected_beads_triangulate_within_0p1_mm_and_pairs_co_register():
    rng = np.random.default_rng(0)
    cams = _cams()
    T_motion = perturb_about(np.eye(4), [4.0, -2.0, 3.0, 2.0, 30.0, -3.0], np.zeros(3))
    sets = [BEADS_MM, BEADS_MM @ T_motion[:3, :3].T + T_motion[:3, 3]]
    pbs = []
    for pts in sets:
        uvs = [detect_beads(_bead_image(c, pts, rng)) for c in cams]
        assert [len(u) for u in uvs] == [len(pts)] * 2
        pb = pair_beads(cams, uvs)
        assert len(pb.labels) == len(pts)
        # every planted bead is found within 0.1 mm, and the triangulation residual is small
        d = np.linalg.norm(pb.pts_world_mm[:, None] - pts[None], axis=2).min(1)
        assert d.max() < 0.1, d
        assert np.sqrt(np.mean(pb.residuals_mm ** 2)) < 0.1
        pbs.append(pb)
    Ts, res = co_register(pbs)
    assert np.allclose(Ts[0], np.eye(4))
    assert np.abs(Ts[1][:3, 3] - T_motion[:3, 3]).max() < 0.15
    R = Ts[1][:3, :3] @ T_motion[:3, :3].T
    assert np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 0.1
    assert res[1] < 0.1


def test_pair_without_enough_beads_is_refused():
    rng = np.random.default_rng(1)
    cams = _cams()
    uvs = [detect_beads(_bead_image(c, BEADS_MM[:2], rng)) for c in cams]
    with pytest.raises(InputError, match="pair 3: 2 bead\\(s\\) seen in both views; at least 3"):
        pair_beads(cams, uvs, name="pair 3")


def test_bead_csv(tmp_path):
    p = tmp_path / "beads.csv"
    p.write_text("pair,camera,bead,u_px,v_px\n0,cam0,a,10.5,20\n0,cam1,a,11,21\n")
    d = read_bead_csv(p)
    assert np.allclose(d[0]["cam0"]["a"], [10.5, 20.0])
    p.write_text("pair,cam,bead,u,v\n")
    with pytest.raises(InputError, match="expected header"):
        read_bead_csv(p)
    p.write_text("pair,camera,bead,u_px,v_px\nx,cam0,a,1,2\n")
    with pytest.raises(InputError, match=":2: pair must be an integer"):
        read_bead_csv(p)
