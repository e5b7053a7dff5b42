"""End to end, through the command line exactly as a user runs it.

Each test writes a phantom with ``kneetrack phantom`` (the planted truth: bone
poses in ``truth/<bone>.tra``, Grood-Suntay kinematics in
``truth/kinematics.csv``, radiographs simulated independently of the tracker's
DRR), runs ``kneetrack track`` and checks that the files it writes recover the
truth within stated tolerances.

Initial guesses. ``kneetrack phantom`` writes a guess at instant 0 only. Its
motion spans a whole flexion cycle whatever the number of frames, so with the
5-8 frames that keep these tests fast the knee turns by up to 30 deg between
frames, beyond what tracking from the previous instant is meant to follow. The
tests therefore write their own ``INIT_DIR`` as a user who placed the bones by
hand does: every instant is a keyframe, the truth moved by exactly
``OFFSET_MM`` (random direction) and turned by exactly ``OFFSET_DEG`` (random
axis) about the bone's centre. Recovering that planted offset is what is
asserted; each test also checks that the start is off by more than its
tolerance, so a run that leaves the bones where they started fails.

Single view. One view fixes a bone's in-plane translation and its rotation well,
its depth along the viewing ray poorly (on these 160-256 px images, 0.9-1.4 mm
pixels at the knee, the single-view stages leave depth errors of 5-16 mm).
Single-view tests therefore assert the in-plane error (in the axes of the camera
that imaged the instant), the rotation, and the kinematics (which the depth of
the pair barely changes, except ``medial_mm``); MbMBT is asserted to fix the
relative depth of the pair.

Tolerances were measured on several phantom seeds (see each test: "measured")
and carry a margin; each is well below the error a wrong result gives.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

import tests.conftest as conftest
from app.cli import main
from core.analysis.evaluation import (
    mtre_mm,
    pose_errors_camera,
    surface_points_model_mm,
)
from core.io.tra import read_tra
from core.io.trial import load_trial

#: Every test here tracks a phantom: tens of seconds each (`pytest -m "not slow"` leaves them out).
pytestmark = pytest.mark.slow

BONES = ("femur", "tibia")
#: Planted offset of every instant's initial guess from the truth.
OFFSET_MM = 5.0
OFFSET_DEG = 5.0
SEED = 11
ANGLES = ("flexion_deg", "adduction_deg", "internal_rotation_deg")


# --- helpers -------------------------------------------------------------------

def make_phantom(d: Path, *args) -> Path:
    """``kneetrack phantom d ARGS --quiet``."""
    assert main(["phantom", str(d), "--quiet", *args]) == 0
    return d


def mesh_centre_model_mm(trial, bone: str) -> np.ndarray:
    return np.asarray(trial.load_mesh(bone).vertices, float).mean(axis=0)


def write_offset_init(ph: Path, init_dir: Path, *, seed: int, offset_mm: float = OFFSET_MM,
                      offset_deg: float = OFFSET_DEG) -> dict:
    """:func:`tests.conftest.write_offset_init` with this file's offsets and bones."""
    return conftest.write_offset_init(ph, init_dir, seed=seed, offset_mm=offset_mm, offset_deg=offset_deg,
                                      bones=BONES)


def track(ph: Path, init_dir: Path, out_dir: Path, *args) -> Path:
    """``kneetrack track PH/trial/trial.toml --init INIT --out OUT ARGS --quiet`` (must succeed)."""
    rc = main(["track", str(ph / "trial" / "trial.toml"), "--init", str(init_dir), "--out", str(out_dir),
               "--quiet", *args])
    assert rc == 0
    return out_dir


def read_csv_columns(path: Path) -> dict:
    """A CSV file -> ``{column: (N,) float array}`` (empty / NaN cells -> NaN)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert rows, f"{path}: no rows"
    return {k: np.array([float(r[k]) if r[k].strip() else np.nan for r in rows]) for k in rows[0]}


def pose_errors(ph: Path, bone: str, T_est) -> dict:
    """Errors of ``T_est`` (N, 4, 4) against ``truth/<bone>.tra``.

    ``mtre``: (N,) mTRE, mm; ``in_plane``: camera -> (N,) mean in-plane displacement of the
    surface points in that camera's axes (x, y), mm; ``cam``: camera -> per-DOF errors of
    the mesh centre (:func:`pose_errors_camera`).
    """
    trial = load_trial(ph / "trial")
    T_true = read_tra(ph / "truth" / f"{bone}.tra")
    pts = surface_points_model_mm(trial.load_mesh(bone), 1000, seed=1)
    c = mesh_centre_model_mm(trial, bone)
    d_world = (np.einsum("nij,mj->nmi", T_est[:, :3, :3], pts) + T_est[:, None, :3, 3]
               - np.einsum("nij,mj->nmi", T_true[:, :3, :3], pts) - T_true[:, None, :3, 3])
    out = {"mtre": mtre_mm(T_est, T_true, pts), "in_plane": {}, "cam": {}}
    for name in trial.camera_names:
        cam = trial.camera(name)
        d_cam = d_world @ np.asarray(cam.R, float).T
        out["in_plane"][name] = np.linalg.norm(d_cam[..., :2], axis=2).mean(axis=1)
        out["cam"][name] = pose_errors_camera(T_est, T_true, cam, c)
    return out


def of_imaging_view(ph: Path, per_camera: dict) -> np.ndarray:
    """(N,) values of ``per_camera[cam]`` taken, at each instant, from the one camera that imaged it."""
    tl = load_trial(ph / "trial").timeline()
    out = np.full(tl.n_instants, np.nan)
    for i in range(tl.n_instants):
        (cam,) = tl.cameras_at(i)
        out[i] = per_camera[cam][i]
    return out


def check_start_is_off(ph: Path, init: dict, *, more_than_mm: float) -> None:
    """The planted initial guesses are off the truth by more than a test's tolerance."""
    for b in BONES:
        assert np.min(pose_errors(ph, b, init[b])["mtre"]) > more_than_mm, b


def check_kinematics(ph: Path, out: Path, instants, *, tol_deg: dict,
                     sign: tuple = ANGLES) -> dict:
    """Exported ``kinematics.csv`` against ``truth/kinematics.csv`` at ``instants``; the errors.

    For the columns in ``sign`` the planted values are also checked to be large enough that
    the opposite sign (``-est``) would miss the truth by more than twice the tolerance, so
    that a sign error fails the test.
    """
    est = read_csv_columns(out / "kinematics.csv")
    ref = read_csv_columns(ph / "truth" / "kinematics.csv")
    assert len(est["index"]) == len(ref["index"])
    np.testing.assert_array_equal(est["index"], ref["index"])
    np.testing.assert_allclose(est["time_s"], ref["time_s"], atol=1e-5)
    err = {}
    for c in ANGLES:
        e, r = est[c][instants], ref[c][instants]
        assert np.all(np.isfinite(e)), c
        err[c] = e - r
        assert np.max(np.abs(err[c])) < tol_deg[c], (c, err[c])
        # the tolerance tells the sign: the opposite sign of the planted values is far outside it
        if c in sign:
            assert np.max(np.abs(-e - r)) > 2.0 * tol_deg[c], (c, "planted range too small to tell the sign")
    return err


# --- left knee, single plane ---------------------------------------------------

@pytest.fixture(scope="module")
def left_knee(tmp_path_factory):
    """A left knee, mediolateral single plane, 256 px, lunge (flexion 0-86 deg, internal
    rotation 0-19 deg, adduction 0-2.6 deg); every instant a keyframe 5 mm / 5 deg off."""
    root = tmp_path_factory.mktemp("e2e_left")
    ph = make_phantom(root / "ph", "--side", "left", "--views", "ml", "--motion", "lunge", "--frames", "6",
                      "--size", "256", "--seed", str(SEED))
    init = write_offset_init(ph, root / "init", seed=SEED)
    return ph, root / "init", init


@pytest.fixture(scope="module")
def left_single(left_knee, tmp_path_factory):
    ph, init_dir, _ = left_knee
    return track(ph, init_dir, tmp_path_factory.mktemp("e2e_left_single") / "out")


def test_left_knee_single_plane_poses(left_knee, left_single):
    ph, _, init = left_knee
    check_start_is_off(ph, init, more_than_mm=4.0)
    for b in BONES:
        T = read_tra(left_single / f"{b}.tra")
        assert np.all(np.isfinite(T)), b                               # every instant tracked
        e = pose_errors(ph, b, T)
        cam = e["cam"]["cam1"]
        # measured (seed 11): in-plane <= 0.57 mm, rotation <= 1.08 deg; depth (not asserted:
        # the single-view stages leave it undetermined on 256 px images) up to 18.6 mm
        assert np.max(e["in_plane"]["cam1"]) < 1.0, (b, e["in_plane"]["cam1"])
        assert np.max(cam["rotation_deg"]) < 2.0, (b, cam["rotation_deg"])


def test_left_knee_kinematics_match_truth(left_knee, left_single):
    ph, _, _ = left_knee
    ref = read_csv_columns(ph / "truth" / "kinematics.csv")
    assert np.ptp(ref["flexion_deg"]) > 80 and np.ptp(ref["internal_rotation_deg"]) > 15
    # internal rotation: the automatic tibial frame differs from the phantom's by a constant
    # ~3.4 deg about the long axis (measured with the true poses), hence its wider bound.
    # Measured (seed 11): flexion <= 0.25, adduction <= 0.73, internal rotation <= 4.23 deg;
    # a left-knee sign error in adduction (peak 2.6 deg) or rotation (19 deg) misses by >= 5 / 38 deg.
    check_kinematics(ph, left_single, slice(None),
                     tol_deg={"flexion_deg": 2.0, "adduction_deg": 2.0, "internal_rotation_deg": 6.0})


# --- MbMBT on the same left knee -----------------------------------------------

MBMBT_INSTANTS = slice(0, 2)


@pytest.fixture(scope="module")
def left_mbmbt(left_knee, tmp_path_factory):
    """MbMBT with the paper's Eq. 1 (``contact_weight = 1``): this procedural phantom's condyles are
    exact tori on its plateau tubes, so the contact term holds the pair. With the default 0 (chosen on
    real knees, whose condyles are not tori: README, MbMBT) the same two instants' depth errors
    differ by up to 4.1 mm (ligaments alone)."""
    ph, init_dir, _ = left_knee
    root = tmp_path_factory.mktemp("e2e_left_mbmbt")
    cfg = root / "paper_eq1.toml"
    cfg.write_text("[mbmbt]\ncontact_weight = 1.0\n")
    return track(ph, init_dir, root / "out", "--method", "mbmbt", "--preset", "quick", "--instants", "0:2",
                 "--config", str(cfg))


def test_mbmbt_recovers_the_pair(left_knee, left_mbmbt):
    ph, _, init = left_knee
    n = len(read_tra(ph / "truth" / "femur.tra"))
    tracked = np.zeros(n, bool)
    tracked[MBMBT_INSTANTS] = True
    z = {}
    for b in BONES:
        T = read_tra(left_mbmbt / f"{b}.tra")
        assert np.all(np.isfinite(T[tracked])) and np.all(np.isnan(T[~tracked])), b
        e = pose_errors(ph, b, T)
        cam = e["cam"]["cam1"]
        # measured (seed 11, instants 0-2): in-plane <= 0.96 mm, rotation <= 1.30 deg
        assert np.max(e["in_plane"]["cam1"][tracked]) < 1.5, (b, e["in_plane"]["cam1"])
        assert np.max(cam["rotation_deg"][tracked]) < 2.5, (b, cam["rotation_deg"])
        z[b] = cam["z_mm"][tracked]
    # the knee model holds the pair together: the bones' depth errors agree (measured <= 2.0 mm;
    # single-body tracking of the same phantom: differences up to 15 mm), though the pair's
    # common depth is as poorly fixed by one view as a single bone's (measured up to 17 mm)
    assert np.max(np.abs(z["femur"] - z["tibia"])) < 3.5, z
    # measured: flexion <= 0.76, adduction <= 1.82, internal rotation <= 3.32 deg (instants 0-2);
    # adduction (<= 0.3 deg planted at instants 0-1) is too small here to tell its sign
    check_kinematics(ph, left_mbmbt, MBMBT_INSTANTS,
                     tol_deg={"flexion_deg": 2.0, "adduction_deg": 2.5, "internal_rotation_deg": 6.0},
                     sign=("flexion_deg", "internal_rotation_deg"))
    est = read_csv_columns(left_mbmbt / "kinematics.csv")
    ref = read_csv_columns(ph / "truth" / "kinematics.csv")
    # mediolateral translation of the tibia (the pair's relative depth): the automatic frames
    # alone are off by ~2.2 mm; measured <= 4.27 mm (single-body tracking: up to 17.7 mm)
    assert np.max(np.abs(est["medial_mm"] - ref["medial_mm"])[MBMBT_INSTANTS]) < 6.0


# --- interleaved biplane ---------------------------------------------------------

@pytest.fixture(scope="module")
def interleaved(tmp_path_factory):
    """Interleaved biplane, 5 frames per camera = 10 instants, each imaged by one camera:
    cam1 (even instants) near-lateral, cam2 (odd instants) near-anterior; 160 px, preset quick."""
    root = tmp_path_factory.mktemp("e2e_interleaved")
    ph = make_phantom(root / "ph", "--views", "interleaved", "--motion", "lunge", "--frames", "5",
                      "--size", "160", "--seed", str(SEED))
    init = write_offset_init(ph, root / "init", seed=SEED)
    out = track(ph, root / "init", root / "out", "--method", "single", "--preset", "quick")
    return ph, init, out


def _imaging_view_errors(ph, out, bone):
    e = pose_errors(ph, bone, read_tra(out / f"{bone}.tra"))
    return (of_imaging_view(ph, e["in_plane"]),
            of_imaging_view(ph, {c: v["rotation_deg"] for c, v in e["cam"].items()}))


def test_interleaved_tracks_every_instant_with_its_view(interleaved):
    ph, init, out = interleaved
    tl = load_trial(ph / "trial").timeline()
    views = [tl.cameras_at(i) for i in range(tl.n_instants)]
    assert tl.n_instants == 10 and views == [["cam1"], ["cam2"]] * 5
    check_start_is_off(ph, init, more_than_mm=4.0)
    timeline = read_csv_columns(out / "timeline.csv")
    np.testing.assert_array_equal(timeline["index"], np.arange(10))
    np.testing.assert_allclose(timeline["time_s"], tl.times_s, atol=1e-5)
    kin = read_csv_columns(out / "kinematics.csv")
    np.testing.assert_array_equal(kin["index"], np.arange(10))
    for c in ANGLES:
        assert np.all(np.isfinite(kin[c])), c
    lateral = np.arange(0, 10, 2)          # the near-lateral view's instants
    for b in BONES:
        assert np.all(np.isfinite(timeline[f"score_{b}"])), b
        T = read_tra(out / f"{b}.tra")
        assert T.shape == (10, 4, 4) and np.all(np.isfinite(T)), b
        # one view per instant: the in-plane error in that view's axes (its depth is not
        # asserted, see the module docstring), and the rotation. Measured (seed 11) at the
        # near-lateral instants: in-plane <= 0.73 mm, rotation <= 1.89 deg.
        in_plane, rot = _imaging_view_errors(ph, out, b)
        assert np.max(in_plane[lateral]) < 1.5, (b, in_plane)
        assert np.max(rot[lateral]) < 3.0, (b, rot)


@pytest.mark.xfail(strict=True, reason="known problem (reported): at the near-anterior view's instant of "
                                       "deepest flexion (instant 5, 92 deg) single-view registration from a "
                                       "5 mm / 5 deg keyframe ends 3-12 mm in-plane and 10-15 deg off "
                                       "(final similarity 0.12-0.18 against >= 0.39 elsewhere), at 160 px "
                                       "with --preset quick and at 256 px with the defaults")
def test_interleaved_in_plane_error_at_every_instant(interleaved):
    ph, _, out = interleaved
    for b in BONES:
        in_plane, rot = _imaging_view_errors(ph, out, b)
        assert np.max(in_plane) < 2.0, (b, in_plane)
        assert np.max(rot) < 5.0, (b, rot)


# --- synchronous biplane ---------------------------------------------------------

@pytest.fixture(scope="module")
def biplane(tmp_path_factory):
    """Synchronous biplane, 5 frames (both views at every instant), 160 px, preset quick."""
    root = tmp_path_factory.mktemp("e2e_biplane")
    ph = make_phantom(root / "ph", "--views", "biplane", "--motion", "lunge", "--frames", "5",
                      "--size", "160", "--seed", str(SEED))
    init = write_offset_init(ph, root / "init", seed=SEED)
    out = track(ph, root / "init", root / "out", "--preset", "quick")
    return ph, init, out


def test_synchronous_biplane_recovers_all_six_dof(biplane):
    ph, init, out = biplane
    check_start_is_off(ph, init, more_than_mm=4.0)
    for b in BONES:
        T = read_tra(out / f"{b}.tra")
        assert T.shape == (5, 4, 4) and np.all(np.isfinite(T)), b
        e = pose_errors(ph, b, T)
        # two views fix depth too: the full mTRE. Measured (seed 11): <= 0.89 mm (1.4 mm pixels)
        assert np.max(e["mtre"]) < 1.5, (b, e["mtre"])
    # measured: flexion <= 0.88, adduction <= 1.24, internal rotation <= 4.35 deg (3.4 of it the
    # automatic tibial frame); adduction's sign is told by the left-knee test
    check_kinematics(ph, out, slice(None),
                     tol_deg={"flexion_deg": 1.5, "adduction_deg": 2.0, "internal_rotation_deg": 5.5},
                     sign=("flexion_deg", "internal_rotation_deg"))
