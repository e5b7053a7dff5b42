"""Write a phantom trial: the trial folder, the truth and the initial guesses.

Layout of ``OUT_DIR``::

    trial/trial.toml                    kneetrack-trial/1 (spec)
    trial/calibration/camN.txt          MayaCam 2.0
    trial/radiographs/camN/frame_0000.png ...   8-bit, bone dark on bright
    trial/volumes/{femur,tibia}.nii.gz  HU, int16, affine = T_model_from_voxel
    trial/models/{femur,tibia}.stl      closed meshes, mm, model frame
    truth/{femur,tibia}.tra             T_world_from_model per timeline instant
    truth/kinematics.csv                index,time_s,flexion_deg,...,medial_mm (Grood-Suntay)
    truth/timeline.csv                  index,time_s,<camera frame columns>
    truth/ligaments.csv                 ligament,bone,x_mm,y_mm,z_mm (model frames)
    truth/shape.toml                    shape parameters and geometry truths
    init/{femur,tibia}.tra              instant 0 only (others NaN), offset from the truth

A knee from real meshes (``bones_dir`` / ``bones``, :mod:`core.phantom.mesh_knee`)
writes the same trial with the model frame = the input mesh frame, the truth
in the automatic anatomical frames (``truth/shape.toml`` [anatomical_frames]),
no ``truth/ligaments.csv`` (real meshes have no analytic attachments; see
shape.toml ``ligaments``), and, with a patella, ``truth/patella.{nii.gz,stl,tra}``
(rendered, not a trial bone). ``truth/imaging.toml`` records the image-formation
options when a realism level or knobs were given (always for mesh knees).

Every file is written atomically; a non-empty ``OUT_DIR`` is refused unless
``overwrite=True``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import nibabel as nib
import numpy as np

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_path, atomic_write_text
from core.io.calibration import write_mayacam2
from core.io.tra import write_tra
from core.io.timeline import build_timeline
from core.geometry.transforms import perturb_about
from core.phantom.contact import seat_condyles
from core.phantom.motion import MOTIONS, Motion, make_motion
from core.phantom.setups import VIEWS, CameraSetup, make_setup
from core.phantom.shapes import BONES, Knee, KneeShape, make_knee, neutral_proximal_mm
from core.phantom.xray import realism_options, simulate_radiograph

CONTACTS = ("prescribed", "seated")

__all__ = ["PhantomResult", "write_phantom", "init_offsets"]


@dataclass
class PhantomResult:
    """What :func:`write_phantom` produced.

    Attributes
    ----------
    out_dir, trial_toml : paths.
    files : every file written (absolute paths).
    knee, motion, setup : the in-memory phantom.
    init_poses : bone -> (N, 4, 4), NaN except instant 0 (model = CT frame).
    T_model_from_acs : bone -> (4, 4) anatomical frame in the written model frame.
    elapsed_s : generation time.
    notes : extra summary lines (mesh knees: units, side, fragments, frames).
    xray_options : the image-formation options used.
    """

    out_dir: Path
    trial_toml: Path
    knee: Knee
    motion: Motion
    setup: CameraSetup
    init_poses: dict
    files: list = field(default_factory=list)
    elapsed_s: float = 0.0
    T_model_from_acs: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    xray_options: dict = field(default_factory=dict)

    def summary(self) -> str:
        """Human-readable lines of what was written."""
        tl = self.motion
        n_img = sum(1 for f in self.files if f.suffix == ".png")
        lines = [f"phantom written to {self.out_dir} in {self.elapsed_s:.1f} s",
                 f"  trial:       {self.trial_toml}",
                 f"  views:       {self.setup.views} ({', '.join(c.name for c in self.setup.cameras)}), "
                 f"{self.setup.cameras[0].width_px}x{self.setup.cameras[0].height_px} px, "
                 f"{n_img} radiographs, {len(tl)} timeline instants",
                 f"  motion:      {tl.profile}, flexion {tl.joint[:, 0].min():.0f}..{tl.joint[:, 0].max():.0f} deg, "
                 f"side {self.knee.side}"]
        lines += [f"  note:        {n}" for n in self.notes]
        for b in BONES:
            v = self.knee.volumes[b]
            lines.append(f"  {b:6s}       volume {v.shape} @ {v.spacing_mm[0]:.2f} mm, "
                         f"mesh {len(self.knee.meshes[b].faces)} triangles")
        truth = self.out_dir / "truth"
        names = [f.name for f in self.files if f.parent == truth]
        lines.append(f"  truth:       {truth} ({', '.join(names)})")
        lines.append(f"  init:        {self.out_dir / 'init'} (femur.tra, tibia.tra: instant 0 only)")
        return "\n".join(lines)


def init_offsets(rng: np.random.Generator, offset_mm: float, offset_deg: float) -> np.ndarray:
    """(6,) perturbation [t_mm(3), rotvec_deg(3)]: exact magnitudes, random directions."""
    a = rng.normal(size=3)
    b = rng.normal(size=3)
    return np.concatenate([offset_mm * a / np.linalg.norm(a), offset_deg * b / np.linalg.norm(b)])


def _toml_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_val(v) -> str:
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_val(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)


def _trial_toml(name: str, side: str, setup: CameraSetup) -> str:
    out = ['format = "kneetrack-trial/1"', f"name = {_toml_str(name)}", f"side = {_toml_str(side)}", ""]
    for i, cam in enumerate(setup.cameras):
        out += ["[[cameras]]", f"name = {_toml_str(cam.name)}",
                f'calibration = "calibration/{cam.name}.txt"',
                f'frames = "radiographs/{cam.name}"',
                f"frame_rate_hz = {setup.frame_rate_hz[i]!r}",
                f"first_frame_time_s = {setup.first_frame_time_s[i]!r}", ""]
    for b in BONES:
        out += ["[[bones]]", f"name = {_toml_str(b)}", f'volume = "volumes/{b}.nii.gz"',
                f'mesh = "models/{b}.stl"', ""]
    return "\n".join(out)


def ct_frames(knee: Knee, shape: KneeShape, side: str) -> dict:
    """``T_model_from_acs`` per bone for a shared CT scanner frame.

    The scanner frame is LPS-like for a supine patient (anatomical anterior ->
    scanner -y, superior -> +z, the anatomical +z -> -x), tilted by a few
    degrees and offset as a real scan; the tibia sits at the extended pose
    (Grood-Suntay zeros at the neutral joint space), so the relative pose of
    the two model frames at the CT scan is the identity.
    """
    from scipy.spatial.transform import Rotation
    from core.phantom.motion import relative_pose
    R0 = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tilt = Rotation.from_euler("xyz", [4.0, -3.0, 6.0], degrees=True).as_matrix()
    T_ct_from_femur = np.eye(4)
    T_ct_from_femur[:3, :3] = tilt @ R0
    T_ct_from_femur[:3, 3] = [12.0, -30.0, 410.0]
    T_f_from_t = relative_pose(0.0, 0.0, 0.0, 0.0, neutral_proximal_mm(shape), 0.0, side=side)
    return {"femur": T_ct_from_femur, "tibia": T_ct_from_femur @ T_f_from_t}


def _shape_toml(knee: Knee, views: str, profile: str, seed: int, voxel_size_mm: float,
                T_model_from_acs: dict) -> str:
    out = ["# Phantom knee geometry truths (in each bone's anatomical frame, ACS, mm)",
           f"side = {_toml_str(knee.side)}", f"views = {_toml_str(views)}", f"motion = {_toml_str(profile)}",
           f"seed = {int(seed)}", f"voxel_size_mm = {float(voxel_size_mm)!r}", "", "[shape]"]
    out += [f"{k} = {_toml_val(v)}" for k, v in knee.shape.as_dict().items()]
    out += ["", "[geometry]"]
    out += [f"{k} = {_toml_val(np.asarray(v).tolist() if np.ndim(v) else float(v))}"
            for k, v in knee.geometry.items()]
    out += ["", "[anatomical_frames]",
            "# T_model_from_anatomical (row-major 4x4) per bone: the ACS in the trial's model (CT) frame"]
    for b, T in T_model_from_acs.items():
        out.append(f"{b} = {_toml_val(np.asarray(T).reshape(-1).tolist())}")
    return "\n".join(out) + "\n"


def _mesh_shape_toml(knee, views: str, profile: str, seed: int, voxel_size_mm: float,
                     T_model_from_acs: dict) -> str:
    """truth/shape.toml of a knee built from meshes: sources, CT model, frames, start pose."""
    from core.phantom.motion import Motion as _M
    out = ["# Phantom knee from real bone meshes (core.phantom.mesh_knee); model frame = the input mesh frame",
           'kind = "meshes"', f"side = {_toml_str(knee.side)}", f"views = {_toml_str(views)}",
           f"motion = {_toml_str(profile)}", f"seed = {int(seed)}", f"voxel_size_mm = {float(voxel_size_mm)!r}",
           "ligaments = " + _toml_str(
               "none written: real meshes have no analytic attachments (transfer a template's with "
               "core.knee.ligaments.transfer_endpoints)"),
           "notes = " + _toml_val([str(n) for n in knee.notes]), "", "[sources]"]
    out += [f"{b} = {_toml_str(p)}" for b, p in knee.sources.items()]
    out += ["", "[ct]"] + [f"{k} = {_toml_val(v)}" for k, v in knee.params.items()]
    out += ["", "[start_pose]", "# Grood-Suntay coordinates of the meshes' own relative pose (instant 0 of the motion)"]
    out += [f"{k} = {float(v)!r}" for k, v in zip(_M.JOINT_COLUMNS, knee.joint_ct)]
    out += ["", "[anatomical_frames]",
            "# T_model_from_anatomical (row-major 4x4) per bone: the automatic ACS in the trial's model (mesh) frame"]
    for b, T in T_model_from_acs.items():
        out.append(f"{b} = {_toml_val(np.asarray(T).reshape(-1).tolist())}")
    return "\n".join(out) + "\n"


def _imaging_toml(realism, opts: dict) -> str:
    out = ["# Image-formation options of the simulated radiographs (core.phantom.xray.simulate_radiograph)",
           f"realism = {_toml_val(float(realism)) if realism is not None else _toml_str('default')}", "",
           "[options]"]
    out += [f"{k} = {_toml_val(list(v) if isinstance(v, tuple) else v)}" for k, v in sorted(opts.items())]
    return "\n".join(out) + "\n"


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputExistsError(f"{out}: folder is not empty (use --force / overwrite=True to write into it)")


def write_phantom(out_dir, *, views: str = "ml", n_frames: int = 30, seed: int = 0,
                  image_size_px: int = 512, shape: KneeShape | None = None, motion: str = "flexion",
                  voxel_size_mm: float = 0.8, side: str | None = None, frame_rate_hz: float = 30.0,
                  init_offset_mm: float = 3.0, init_offset_deg: float = 3.0, overwrite: bool = False,
                  ct_frame: bool = True, contact: str = "prescribed", progress=None,
                  bones_dir=None, bones: dict | None = None, bones_units: str = "auto",
                  ct_options: dict | None = None, realism: float | None = None,
                  motion_fraction: float = 1.0, **xray_options) -> PhantomResult:
    """Generate and write a phantom trial (layout: module docstring).

    Parameters
    ----------
    out_dir : output folder (created; must be empty unless ``overwrite``).
    views : 'ml' | 'biplane' | 'interleaved'.
    n_frames : frames per camera.
    seed : seeds texture, world motion, noise and the initial-guess offsets.
    image_size_px : W = H of every camera.
    shape : knee shape (default :class:`KneeShape`).
    motion : 'flexion' | 'lunge' | 'hop'.
    motion_fraction : the trial spans this fraction of the motion profile (1 = all of it;
        :func:`core.phantom.motion.make_motion` ``fraction``).
    contact : 'prescribed' (all six joint components as the profile says; the
        condyles may float above or sink into the plateaus) or 'seated'
        (proximal translation and adduction solved per instant so that both
        compartments keep their extension gap: weight-bearing contact, see
        :mod:`core.phantom.contact`).
    voxel_size_mm : CT voxel size.
    side : 'right' | 'left' (default right; for meshes: from the ``_r`` / ``_l``
        tokens of the file names, else right).
    bones_dir : a folder (or a path prefix ``DIR/NAME_``) of femur / tibia
        (+ fibula, patella) meshes in one frame (:func:`core.phantom.mesh_knee.find_bone_files`);
        builds the knee from them instead of the procedural shapes.
    bones : bone -> path or Trimesh, the explicit form (overrides ``bones_dir`` entries).
    bones_units : 'mm' | 'm' | 'auto' (metres detected from the extent).
    ct_options : keyword arguments of :func:`core.phantom.mesh_knee.make_mesh_knee`
        (``supersample``, ``cortical_thickness_mm``, ``cortical_hu``, ``acs``, ...).
    realism : image-formation preset level 0..3 (:func:`core.phantom.xray.realism_options`;
        1 = the defaults); ``xray_options`` override single knobs.
    frame_rate_hz : per camera.
    init_offset_mm, init_offset_deg : the initial guess at instant 0 is the truth
        moved by exactly this translation (random direction) and rotated by
        exactly this angle (random axis) about the bone's volume centre.
    ct_frame : (procedural knee) write both bones in one shared CT scanner frame (as a real CT of
        the knee: supine LPS-like axes, the bones at their extended relative
        pose), so the model frames are not the anatomical frames; the truth
        ``T_model_from_acs`` per bone goes to ``truth/shape.toml``. False keeps
        each bone in its own anatomical frame.
    progress : optional callable(str) for progress messages.
    xray_options : passed to :func:`core.phantom.xray.simulate_radiograph`.

    Returns
    -------
    PhantomResult
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    if views not in VIEWS:
        raise InputError(f"views must be one of {', '.join(VIEWS)}, got {views!r}")
    if motion not in MOTIONS:
        raise InputError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    if contact not in CONTACTS:
        raise InputError(f"contact must be one of {', '.join(CONTACTS)}, got {contact!r}")
    if int(n_frames) < 1:
        raise InputError(f"frames must be >= 1, got {n_frames}")
    if int(image_size_px) < 16:
        raise InputError(f"image size must be >= 16 px, got {image_size_px}")
    _check_out_dir(out, overwrite)
    say = progress or (lambda s: None)
    n_frames = int(n_frames)
    rng = np.random.default_rng(seed)
    from_meshes = bones_dir is not None or bones is not None
    opts = realism_options(realism) if realism is not None else {}
    opts.update(xray_options)
    if from_meshes:
        from core.phantom.mesh_knee import find_bone_files, make_mesh_knee
        if shape is not None:
            raise InputError("give either a shape (procedural knee) or bone meshes, not both")
        mapping = dict(find_bone_files(bones_dir, side)) if bones_dir is not None else {}
        mapping.update(bones or {})
        say("building the knee from meshes")
        knee = make_mesh_knee(mapping, voxel_size_mm, side=side, seed=int(rng.integers(2 ** 31)),
                              units=bones_units, progress=say, **(ct_options or {}))
        side = knee.side
        neutral = float(knee.joint_ct[4])
        offset = np.array(knee.joint_ct, float)
        offset[4] = 0.0
    else:
        side = side or "right"
        shape = shape or KneeShape()
        say("building the knee")
        knee = make_knee(shape, voxel_size_mm, side=side, seed=int(rng.integers(2 ** 31)))
        neutral, offset = neutral_proximal_mm(shape), None
    setup = make_setup(views, image_size_px=image_size_px, frame_rate_hz=frame_rate_hz)
    if opts.get("focal_spot_mm", 0.0) > 0:
        opts.setdefault("detector_distance_mm", setup.detector_distance_mm)
    tl = build_timeline([(c.name, n_frames, setup.frame_rate_hz[i], setup.first_frame_time_s[i])
                         for i, c in enumerate(setup.cameras)])
    mot = make_motion(tl.times_s, profile=motion, side=side,
                      neutral_proximal_mm=neutral, seed=int(rng.integers(2 ** 31)), joint_offset=offset,
                      fraction=motion_fraction)
    patella = from_meshes and "patella" in knee.volumes
    if contact == "seated":
        say("seating the condyles")
        mot = seat_condyles(mot, knee)
    files: list[Path] = []
    trial = out / "trial"
    ow = bool(overwrite)

    def wrote(p):
        files.append(Path(p).resolve())

    # calibrations, radiographs
    for ci, cam in enumerate(setup.cameras):
        p = trial / "calibration" / f"{cam.name}.txt"
        write_mayacam2(p, cam, overwrite=ow)
        wrote(p)
        fdir = trial / "radiographs" / cam.name
        fdir.mkdir(parents=True, exist_ok=True)
        if ow:                                   # stale frames would join the sequence
            for old in fdir.glob("frame_*.png"):
                old.unlink()
        for n in range(n_frames):
            i = tl.instant_of(cam.name, n)
            say(f"{cam.name} frame {n + 1}/{n_frames}")
            poses_i = {b: mot.poses[b][i] for b in BONES}
            if patella:
                poses_i["patella"] = mot.T_world_from_femur[i] @ knee.patella_pose_in_femur(
                    mot.joint[i, 0] - knee.joint_ct[0])
            img = simulate_radiograph(knee, poses_i, cam, rng, **opts)
            p = fdir / f"frame_{n:04d}.png"
            with atomic_path(p, suffix=".png", overwrite=ow) as tmp:
                if not cv2.imwrite(str(tmp), img):
                    raise OSError(f"{p}: could not write PNG")
            wrote(p)
    # model (CT) frames: T_model_from_acs per bone
    if from_meshes:
        T_model_from_acs = {b: knee.T_mesh_from_acs[b] for b in BONES}
    else:
        T_model_from_acs = ct_frames(knee, shape, side) if ct_frame else {b: np.eye(4) for b in BONES}
    T_acs_from_model = {b: np.linalg.inv(T_model_from_acs[b]) for b in BONES}
    truth_poses = {b: mot.poses[b] @ T_acs_from_model[b] for b in BONES}
    # volumes, meshes
    for b in BONES:
        v = knee.volumes[b]
        img = nib.Nifti1Image(np.rint(v.voxels_hu).astype(np.int16), T_model_from_acs[b] @ v.T_model_from_voxel)
        img.header.set_xyzt_units("mm", "sec")
        p = trial / "volumes" / f"{b}.nii.gz"
        with atomic_path(p, suffix=".nii.gz", overwrite=ow) as tmp:
            nib.save(img, str(tmp))
        wrote(p)
        p = trial / "models" / f"{b}.stl"
        with atomic_path(p, suffix=".stl", overwrite=ow) as tmp:
            knee.meshes[b].copy().apply_transform(T_model_from_acs[b]).export(str(tmp), file_type="stl")
        wrote(p)
    p = trial / "trial.toml"
    atomic_write_text(p, _trial_toml(f"phantom_{views}_{motion}_s{seed}", side, setup), overwrite=ow)
    wrote(p)
    trial_toml = p
    # truth
    truth = out / "truth"
    for b in BONES:
        p = truth / f"{b}.tra"
        write_tra(p, truth_poses[b], overwrite=ow)
        wrote(p)
    rows = ["index,time_s," + ",".join(Motion.JOINT_COLUMNS)]
    for i in range(len(mot)):
        rows.append(f"{i},{float(mot.times_s[i])!r}," + ",".join(f"{x:.6f}" for x in mot.joint[i]))
    p = truth / "kinematics.csv"
    atomic_write_text(p, "\n".join(rows) + "\n", overwrite=ow)
    wrote(p)
    names = tl.camera_names
    rows = ["index,time_s," + ",".join(f"{c}_frame" for c in names)]
    for i in range(tl.n_instants):
        rows.append(f"{i},{float(tl.times_s[i])!r}," + ",".join(str(tl.frame_of(c, i)) for c in names))
    p = truth / "timeline.csv"
    atomic_write_text(p, "\n".join(rows) + "\n", overwrite=ow)
    wrote(p)
    if not from_meshes:
        rows = ["ligament,bone,x_mm,y_mm,z_mm"]
        for name, (pf, pt) in knee.ligaments.items():
            pf = T_model_from_acs["femur"][:3, :3] @ pf + T_model_from_acs["femur"][:3, 3]
            pt = T_model_from_acs["tibia"][:3, :3] @ pt + T_model_from_acs["tibia"][:3, 3]
            rows.append(f"{name},femur," + ",".join(f"{x:.4f}" for x in pf))
            rows.append(f"{name},tibia," + ",".join(f"{x:.4f}" for x in pt))
        p = truth / "ligaments.csv"
        atomic_write_text(p, "\n".join(rows) + "\n", overwrite=ow)
        wrote(p)
    p = truth / "shape.toml"
    text = (_mesh_shape_toml(knee, views, motion, seed, voxel_size_mm, T_model_from_acs) if from_meshes
            else _shape_toml(knee, views, motion, seed, voxel_size_mm, T_model_from_acs))
    atomic_write_text(p, text, overwrite=ow)
    wrote(p)
    if from_meshes or realism is not None or xray_options:
        p = truth / "imaging.toml"
        atomic_write_text(p, _imaging_toml(realism, opts), overwrite=ow)
        wrote(p)
    if patella:
        # the rendered patella: volume, mesh (input mesh frame) and its true poses
        T_m = knee.T_mesh_from_acs["patella"]
        v = knee.volumes["patella"]
        img = nib.Nifti1Image(np.rint(v.voxels_hu).astype(np.int16), T_m @ v.T_model_from_voxel)
        img.header.set_xyzt_units("mm", "sec")
        p = truth / "patella.nii.gz"
        with atomic_path(p, suffix=".nii.gz", overwrite=ow) as tmp:
            nib.save(img, str(tmp))
        wrote(p)
        p = truth / "patella.stl"
        with atomic_path(p, suffix=".stl", overwrite=ow) as tmp:
            knee.meshes["patella"].copy().apply_transform(T_m).export(str(tmp), file_type="stl")
        wrote(p)
        T_inv = np.linalg.inv(T_m)
        P = np.stack([mot.T_world_from_femur[i] @ knee.patella_pose_in_femur(mot.joint[i, 0] - knee.joint_ct[0])
                      @ T_inv for i in range(len(mot))])
        p = truth / "patella.tra"
        write_tra(p, P, overwrite=ow)
        wrote(p)
    # initial guesses: instant 0 only
    init_poses = {}
    for b in BONES:
        T0 = truth_poses[b][0]
        c_model = T_model_from_acs[b][:3, :3] @ knee.volumes[b].centre_model_mm() + T_model_from_acs[b][:3, 3]
        centre = T0[:3, :3] @ c_model + T0[:3, 3]
        P = np.full((len(mot), 4, 4), np.nan)
        P[0] = perturb_about(T0, init_offsets(rng, init_offset_mm, init_offset_deg), centre)
        init_poses[b] = P
        p = out / "init" / f"{b}.tra"
        write_tra(p, P, overwrite=ow)
        wrote(p)
    res = PhantomResult(out.resolve(), trial_toml.resolve(), knee, mot, setup, init_poses, files,
                        time.perf_counter() - t_start, T_model_from_acs,
                        list(getattr(knee, "notes", [])), dict(opts))
    return res
