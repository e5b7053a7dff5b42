"""What bench_tracking.py and bench_mbmbt.py share for real knees (``--knees``).

The knees are the nine of ``../shared/data/staple_knees`` (msk-STAPLE bone
datasets, CC BY-NC 4.0: benchmarks only, never copied into the repository).
A phantom trial is built from each knee's femur and tibia meshes by
:func:`core.phantom.write_phantom` (``bones_dir``), cached under ``--keep``
in a folder whose name carries a hash of every parameter (and of the
generator's source and the mesh files), so a changed parameter or generator
makes a new phantom. Also here: the printed header (data, image settings,
machine, command line), what a trained component was trained on, the
optical-axis error of a bone's anatomical origin and small table helpers.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import shutil
import sys
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from core.phantom.mesh_knee import CT_MODES  # noqa: E402  (--ct: the CT realism modes)
#: Default location of the real knees (CI has ../shared/data beside the clone).
STAPLE_DIR = REPO.parent / "shared" / "data" / "staple_knees"
#: knee -> (file-name prefix, side).
KNEES = {
    "ICL_MRI_r": ("ICL_MRI_", "right"),
    "JIA_MRI_l": ("JIA_MRI_", "left"),
    "JIA_MRI_r": ("JIA_MRI_", "right"),
    "MC22_l": ("MC22_", "left"),
    "MC22_r": ("MC22_", "right"),
    "TLEM2_CT_l": ("TLEM2_CT_", "left"),
    "TLEM2_CT_r": ("TLEM2_CT_", "right"),
    "TLEM2_MRI_l": ("TLEM2_MRI_", "left"),
    "TLEM2_MRI_r": ("TLEM2_MRI_", "right"),
}
#: knee -> person (left and right knees of one person, and the CT and MRI
#: segmentations of the one TLEM 2.0 cadaver, are one subject for leave-one-subject-out).
SUBJECT = {k: k.split("_")[0] for k in KNEES}
BONES = ("femur", "tibia")


# ----------------------------------------------------------------------------- options

def parse_knees(spec: str) -> list[str]:
    """``'all'`` or a comma list of :data:`KNEES` names."""
    if spec.strip().lower() == "all":
        return list(KNEES)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in KNEES]
    if bad:
        raise SystemExit(f"--knees: unknown knee(s) {', '.join(bad)} (known: all, {', '.join(KNEES)})")
    return names


def parse_list(spec: str, what: str, choices=None, cast=str) -> list:
    """A comma list, each item cast and checked against ``choices``."""
    try:
        items = [cast(s.strip()) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--{what}: cannot read {spec!r}") from None
    if not items:
        raise SystemExit(f"--{what}: empty list")
    if choices is not None:
        bad = [i for i in items if i not in choices]
        if bad:
            raise SystemExit(f"--{what}: {', '.join(map(str, bad))} not in {', '.join(map(str, choices))}")
    return items


def parse_realism(spec: str | None) -> list[float]:
    """Realism levels 0..3 (:func:`core.phantom.xray.realism_options`); None = [1]."""
    levels = parse_list(spec or "1", "realism", cast=float)
    bad = [x for x in levels if not 0.0 <= x <= 3.0]
    if bad:
        raise SystemExit(f"--realism: levels must be in 0..3, got {', '.join(map(str, bad))}")
    return levels


def add_real_knee_options(ap) -> None:
    """The options of the real-knee mode (both scripts)."""
    g = ap.add_argument_group("real knees (staple_knees, CC BY-NC: benchmarks only)")
    g.add_argument("--knees", default=None,
                   help="comma list of knees or 'all' (" + ", ".join(KNEES) + "); "
                        "without it the built-in procedural phantom is benched")
    g.add_argument("--realism", default=None,
                   help="image-formation realism levels 0..3, a sweep (e.g. 0,1,2; default 1)")
    g.add_argument("--data", default=str(STAPLE_DIR), help="the staple_knees folder (default %(default)s)")
    g.add_argument("--ct", default=None,
                   help="CT of the DRR vs the radiographs' anatomy, a sweep of " + ", ".join(CT_MODES)
                        + " (default same: radiographs rendered from the CT itself)")


def realism_ct_cases(levels: list[float], ct_spec: str | None) -> list[tuple[float, str, str]]:
    """``(realism, ct, label)`` for every realism level x ``--ct`` mode (default 'same')."""
    cts = parse_list(ct_spec or "same", "ct", tuple(CT_MODES))
    return [(lv, ct, f"realism {lv:g}" + ("" if ct == "same" else f", CT {ct}")) for lv in levels for ct in cts]


def refuse_real_only(a, names: tuple) -> None:
    """Exit when a real-knee option was given without ``--knees`` (the procedural mode ignores it)."""
    given = [f"--{n}" for n in names if getattr(a, n, None) is not None]
    if given and not a.knees:
        raise SystemExit(f"{', '.join(given)}: only with --knees (real knees)")


def available_knees(knees: list[str], data_dir: Path) -> list[str]:
    """The knees whose femur and tibia meshes are in ``data_dir``; prints why others are skipped."""
    if not data_dir.is_dir():
        print(f"real knees skipped: {data_dir} not found (../shared/data is not part of a fresh clone; "
              "give --data DIR)")
        return []
    from core.errors import InputError
    from core.phantom.mesh_knee import find_bone_files
    out = []
    for k in knees:
        prefix, side = KNEES[k]
        try:
            find_bone_files(data_dir / prefix, side)
        except InputError as exc:
            print(f"knee {k} skipped: {exc}")
            continue
        out.append(k)
    return out


# ----------------------------------------------------------------------------- phantoms

@dataclass(frozen=True)
class PhantomSpec:
    """Every parameter of a real-knee phantom (the cache key)."""

    knee: str
    views: str
    motion: str
    realism: float
    n_frames: int
    image_size_px: int
    seed: int = 0
    voxel_size_mm: float = 0.8
    init_offset_mm: float = 3.0
    init_offset_deg: float = 3.0
    ct: str = "same"
    contact: str = "prescribed"

    def label(self) -> str:
        return (f"{self.knee}_{self.views}_{self.motion}_r{self.realism:g}_f{self.n_frames}_"
                f"{self.image_size_px}px_s{self.seed}" + ("" if self.ct == "same" else f"_ct-{self.ct}")
                + ("" if self.contact == "prescribed" else f"_{self.contact}"))


def _generator_digest() -> str:
    """Hash of the phantom generator's source (a changed generator makes new phantoms)."""
    h = hashlib.sha1()
    for p in sorted((REPO / "core" / "phantom").glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _files_digest(files: dict) -> dict:
    return {b: {"path": str(p), "bytes": Path(p).stat().st_size} for b, p in sorted(files.items())}


def ensure_phantom(root: Path, spec: PhantomSpec, data_dir: Path) -> tuple[Path, float]:
    """The phantom folder of ``spec`` under ``root`` (generated unless cached) and its generation time (s; 0 if cached).

    The folder is complete when its ``bench_phantom.json`` (written last) exists.
    """
    from core.phantom import write_phantom
    from core.phantom.mesh_knee import find_bone_files
    prefix, side = KNEES[spec.knee]
    files = find_bone_files(data_dir / prefix, side)
    key = {"spec": asdict(spec), "meshes": _files_digest(files), "generator": _generator_digest()}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    d = Path(root) / f"{spec.label()}_{digest}"
    marker = d / "bench_phantom.json"
    if marker.is_file():
        return d, 0.0
    if d.exists():
        shutil.rmtree(d)                 # an interrupted generation
    t0 = time.perf_counter()
    write_phantom(d, bones_dir=data_dir / prefix, side=side, views=spec.views, motion=spec.motion,
                  realism=spec.realism, n_frames=spec.n_frames, image_size_px=spec.image_size_px,
                  seed=spec.seed, voxel_size_mm=spec.voxel_size_mm, init_offset_mm=spec.init_offset_mm,
                  init_offset_deg=spec.init_offset_deg, overwrite=True, ct_options=CT_MODES[spec.ct],
                  contact=spec.contact)
    dt = time.perf_counter() - t0
    marker.write_text(json.dumps(key, indent=2, sort_keys=True) + "\n")
    return d, dt


def anatomical_frames(d: Path) -> dict:
    """bone -> (4, 4) ``T_model_from_acs`` written by the generator (truth/shape.toml)."""
    sh = tomllib.loads((Path(d) / "truth" / "shape.toml").read_text())
    return {b: np.array(sh["anatomical_frames"][b], float).reshape(4, 4) for b in BONES}


def max_flexion_step_deg(d: Path) -> float:
    """Largest change of the planted flexion between consecutive instants (truth/kinematics.csv), deg.

    The motion profile spans the trial whatever the frame count, so few frames
    mean large steps (10 frames of the flexion: ~24 deg per instant).
    """
    import csv
    with open(Path(d) / "truth" / "kinematics.csv", newline="") as fh:
        flex = np.array([float(r["flexion_deg"]) for r in csv.DictReader(fh)])
    return float(np.max(np.abs(np.diff(flex)))) if len(flex) > 1 else 0.0


def sbmbt_cache_path(d: Path, cfg) -> Path:
    """Where SbMBT poses (single-body tracking with ``cfg.tracking``) of phantom ``d`` are saved.

    Written by both scripts, read back by ``bench_mbmbt.py --reuse-sbmbt``; the
    key is the tracking config only (valid while the tracking code is unchanged).
    """
    return Path(d) / f"sbmbt_{hashlib.sha1(repr(cfg.tracking).encode()).hexdigest()[:12]}.npz"


def knee_point_errors_camera(T_est, T_true, A: np.ndarray, camera) -> dict:
    """:func:`core.analysis.evaluation.pose_errors_camera` about the bone's anatomical origin (at the knee).

    ``z_mm`` is the optical-axis (depth) error, + = away from the source.
    """
    from core.analysis.evaluation import pose_errors_camera
    return pose_errors_camera(T_est, T_true, camera, np.asarray(A, float)[:3, 3])


# ----------------------------------------------------------------------------- provenance

def machine_lines() -> list[str]:
    """Machine, load and command line."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    la = os.getloadavg()
    return [f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores ({usable} usable), "
            f"load average {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} (1 / 5 / 15 min); "
            f"Python {platform.python_version()}; {time.strftime('%Y-%m-%d %H:%M')}",
            "command: " + " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv])]


def image_lines(views: list[str], size_px: int, frames: int, realism: list[float], frame_rate_hz: float = 30.0) -> list[str]:
    """Camera geometry of the phantom set-ups and the image-formation options per realism level."""
    from core.phantom import make_setup, realism_options
    out = []
    for v in views:
        s = make_setup(v, image_size_px=size_px, frame_rate_hz=frame_rate_hz)
        c = s.cameras[0]
        src_mm = float(np.linalg.norm(c.t_mm))             # source to the world origin (the knee)
        fov_mm = c.width_px * src_mm / float(c.K[0, 0])
        out.append(f"images: {v}: {len(s.cameras)} camera(s), {size_px}x{size_px} px, {frames} frames per camera at "
                   f"{frame_rate_hz:g} Hz, source-to-knee {src_mm:.0f} mm, source-to-detector "
                   f"{s.detector_distance_mm:.0f} mm, field {fov_mm:.0f} mm at the knee "
                   f"({fov_mm / c.width_px:.2f} mm per px)")
    for r in realism:
        o = realism_options(r)
        keys = ("blur_px", "scatter_fraction", "noise", "photons", "soft_tissue", "soft_tissue_density",
                "fov_diameter", "gamma", "focal_spot_mm", "display")
        out.append(f"realism {r:g}: " + ", ".join(f"{k}={_short(o[k])}" for k in keys if k in o))
    return out


def _short(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def training_lines(knees: list[str]) -> tuple[list[str], bool]:
    """What the trained parts of MbMBT (ratio model, knee template) were trained on; (lines, is_loso).

    The ratio model's training set is ``resources/knee_template/ratio_training.csv``
    (:func:`core.knee.ratio_model.default_ratio_model`); its ``subject`` column
    is compared with the tested subjects. The run path has no setting to train
    it per left-out subject, so an overlap is reported, not worked around.
    """
    import csv
    tdir = REPO / "resources" / "knee_template"
    lines = []
    tested = sorted({SUBJECT[k] for k in knees})
    subjects = set()
    p = tdir / "ratio_training.csv"
    if p.is_file():
        with open(p, newline="") as fh:
            subjects = {row["subject"] for row in csv.DictReader(fh)}
    # integer subject ids: a generated population (real-knee variants / procedural), never a staple person
    generated = bool(subjects) and all(s.strip().lstrip("-").isdigit() for s in subjects)
    overlap = sorted(s for s in tested if any(s.lower() in t.lower() for t in subjects))
    t = tdir / "template.toml"
    made_from = ""
    if t.is_file():
        made_from = tomllib.loads(t.read_text()).get("generated_from", {}).get("ratio_training", "")
    if generated:
        lines.append(f"ratio model (L3D/L2D forests): trained on {made_from or f'{len(subjects)} generated subjects'} "
                     f"({p.relative_to(REPO)}), none of the tested subjects ({', '.join(tested)}): every tested "
                     "subject is left out (leave-one-subject-out holds trivially)")
    elif overlap:
        lines.append(f"WARNING ratio model NOT leave-one-subject-out: {p.relative_to(REPO)} holds tested "
                     f"subject(s) {', '.join(overlap)}; the run path takes no per-subject ratio model, so these "
                     "figures are optimistic")
    else:
        lines.append(f"ratio model: trained on subjects {', '.join(sorted(subjects)) or '(none found)'} "
                     f"({p.relative_to(REPO)}), none of the tested subjects ({', '.join(tested)})")
    t = tdir / "template.toml"
    if t.is_file():
        head = [ln.lstrip("# ").rstrip() for ln in t.read_text().splitlines()[:4] if ln.startswith("#")]
        lines.append("knee template (ligament endpoints): " + " ".join(head))
    lines.append("subjects for leave-one-subject-out: " + "; ".join(
        f"{s} = {', '.join(k for k in KNEES if SUBJECT[k] == s)}" for s in sorted(set(SUBJECT.values()))))
    return lines, generated or not overlap


def header(title: str, data_dir: Path, knees: list[str], extra: list[str]) -> str:
    """The header every real-knee run prints."""
    lines = ["=" * 100, title,
             f"data: {data_dir} (msk-STAPLE bone datasets, CC BY-NC 4.0; benchmarks only): "
             f"{len(knees)} knee(s) of {len({SUBJECT[k] for k in knees})} subject(s): {', '.join(knees)}",
             "phantoms: core.phantom.write_phantom(bones_dir=...) per knee: CT sub-volumes from the meshes, "
             "kinematics in the automatic anatomical frames (truth/shape.toml), both for the truth and the estimate"]
    lines += extra + machine_lines() + ["=" * 100]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- tables

def mean_worst(rows: list[dict], worst: dict) -> tuple[dict, dict]:
    """Mean and worst row of several rows of numbers.

    ``worst[col]`` is 'max', 'min' or 'abs' (the value of largest magnitude, signed);
    columns named ``*_s`` aggregate as the median in the mean row.
    """
    mean, bad = {}, {}
    for c in rows[0]:
        v = np.array([r[c] for r in rows], float)
        f = v[np.isfinite(v)]
        if len(f) == 0:
            mean[c] = bad[c] = float("nan")
            continue
        mean[c] = float(np.median(f) if c.endswith("_s") else np.mean(f))
        how = worst.get(c, "max")
        bad[c] = float(f.max() if how == "max" else f.min() if how == "min" else f[np.argmax(np.abs(f))])
    return mean, bad


def fmt_num(v, digits: int = 2) -> str:
    """A number, a (mean, sd) pair as ``m ± s``, or '-' for NaN."""
    if isinstance(v, tuple):
        m, s = v
        return fmt_num(m, digits) + (f" ± {fmt_num(s, digits)}" if np.isfinite(s) else "")
    if v is None or not np.isfinite(v):
        return "-"
    s = f"{v:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def text_table(rows: list[list[str]], title: str | None = None) -> str:
    """Plain text table; first row is the header, first column left-aligned."""
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = [title] if title else []
    for j, r in enumerate(rows):
        out.append("  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)).rstrip())
        if j == 0:
            out.append("  ".join("-" * x for x in w))
    return "\n".join(out)
