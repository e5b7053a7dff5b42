"""A study: many trials x methods, run as independent tasks (``kneetrack batch STUDY.toml``).

Study file (``study.toml``, format ``kneetrack-study/1``; paths relative to its folder)::

    format = "kneetrack-study/1"
    name = "knee study"                 # optional (default: the file's stem)

    [[methods]]                         # one or more
    name = "quick"                      # label in outputs (default: method); unique
    method = "single"                   # single | mbmbt (core.runs.pipeline.METHODS)
    preset = "quick"                    # optional packaged preset (resources/presets)
    config = "configs/mine.toml"        # optional config file over the defaults and the preset
    optimizer = "cmaes"                 # optional: cmaes | ga
    bones = ["femur", "tibia"]          # optional (default: the trial's / femur + tibia for mbmbt)
    [methods.tracking]                  # optional inline overrides, applied last (keys of
    seed = 3                            # resources/kneetrack.toml; [methods.mbmbt] likewise)

    [[trials]]                          # one or more
    path = "S01/*/trial.toml"           # a trial.toml, its folder, or a glob of either
    init = "init"                       # initial guesses, relative to each trial's folder (default "init")
    subject = "S01"                     # required
    activity = "flexion"                # required
    condition = "pre"                   # optional (default "")
    side = "right"                      # optional; must equal the trial's side
    label = "flexion_01"                # optional, one trial only (default: the trial's name)
    methods = ["quick"]                 # optional subset of the methods (default: all)

Each (trial, method) is a :class:`StudyTask`; its outputs go to
``OUT/tasks/<subject>/<activity>/<condition or ->/<trial>/<method>/`` (the
``kneetrack track`` output folder) with ``provenance.json`` beside them, written
last. A task is *complete* when that record's task hash equals the task's
current one (content hashes of every input file, the initial guesses, the full
resolved configuration, method and bones; not the code version, which is
recorded) and every output it lists still has its recorded hash.

Everything in this module is plain Python (no dask): :func:`run_task` is the
function a worker runs, :mod:`core.runs.batch` distributes it.
"""
from __future__ import annotations

import csv
import dataclasses
import glob
import hashlib
import io
import json
import os
import platform
import re
import socket
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_path, atomic_write_text
from core.io.toml_file import read_toml

__all__ = ["STUDY_FORMAT", "StudyMethod", "StudyTrial", "StudyTask", "Study", "load_study", "resolve_method_config",
           "check_task_inputs", "input_files", "hash_file", "task_hash", "task_complete", "run_task",
           "kneetrack_version", "git_commit", "machine_info", "merge_study", "MERGED_COLUMNS", "write_merged",
           "KINEMATICS_DOFS", "PROVENANCE_NAME"]

STUDY_FORMAT = "kneetrack-study/1"
PROVENANCE_NAME = "provenance.json"
#: The six joint coordinates of ``kinematics.csv`` (README: signs).
KINEMATICS_DOFS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm")

_TOP_KEYS = {"format", "name", "methods", "trials"}
_METHOD_KEYS = {"name", "method", "preset", "config", "optimizer", "bones", "tracking", "mbmbt"}
_TRIAL_KEYS = {"path", "init", "subject", "activity", "condition", "side", "label", "methods"}
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


# --- the study model ------------------------------------------------------------------------
@dataclass(frozen=True)
class StudyMethod:
    """One ``[[methods]]`` entry, with its configuration resolved (``config``: a RunConfig)."""

    name: str
    method: str
    config: object
    bones: tuple[str, ...] | None = None
    preset: str | None = None
    config_path: str | None = None
    optimizer: str | None = None


@dataclass(frozen=True)
class StudyTrial:
    """One trial matched by a ``[[trials]]`` entry (``entry``: 'trials[k]', for messages)."""

    entry: str
    trial_path: Path
    init_dir: Path
    subject: str
    activity: str
    condition: str
    side: str | None
    label: str | None
    methods: tuple[str, ...]


@dataclass(frozen=True)
class StudyTask:
    """One (trial, method) of a study: what a worker runs, and where its outputs go."""

    task_id: str
    trial: StudyTrial
    method: StudyMethod
    trial_label: str
    side: str

    @property
    def rel_dir(self) -> str:
        """Output folder relative to ``OUT/tasks``."""
        return self.task_id

    def labels(self) -> dict:
        return {"subject": self.trial.subject, "side": self.side, "activity": self.trial.activity,
                "condition": self.trial.condition, "trial": self.trial_label, "method": self.method.name}


@dataclass
class Study:
    """A validated study file: its methods, trials and the task list."""

    path: Path
    name: str
    methods: dict[str, StudyMethod]
    trials: list[StudyTrial]
    tasks: list[StudyTask] = field(default_factory=list)


def _str_key(d: dict, key: str, where: str, src: str, *, required: bool = False, default=None):
    if key not in d:
        if required:
            raise InputError(f"{src}: {where}: missing key '{key}'")
        return default
    v = d[key]
    if not isinstance(v, str) or (required and not v.strip()):
        raise InputError(f"{src}: {where}: '{key}' must be a non-empty string, not {v!r}")
    return v


def _str_list(d: dict, key: str, where: str, src: str):
    if key not in d:
        return None
    v = d[key]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
        raise InputError(f"{src}: {where}: '{key}' must be a non-empty array of strings, not {v!r}")
    return tuple(v)


def resolve_method_config(entry: dict, study_dir: Path, where: str, src: str):
    """The RunConfig of a ``[[methods]]`` entry: defaults, preset, config file, inline tables, optimizer.

    Each layer is validated as :func:`core.runs.config.load_run_config` validates it; an error
    names the study file and the entry (or the config file and its key).
    """
    from core.runs import config as rc
    preset = _str_key(entry, "preset", where, src)
    cfg_file = _str_key(entry, "config", where, src)
    optimizer = _str_key(entry, "optimizer", where, src)
    if preset is not None and preset not in rc.PRESETS:
        raise InputError(f"{src}: {where}: unknown preset {preset!r} (choose {', '.join(rc.PRESETS)})")
    if optimizer is not None and optimizer not in ("cmaes", "ga"):
        raise InputError(f"{src}: {where}: unknown optimizer {optimizer!r} (choose cmaes or ga)")
    cfg_path = None
    if cfg_file is not None:
        cfg_path = (study_dir / cfg_file).resolve()
        if not cfg_path.is_file():
            raise InputError(f"{src}: {where}: config file {cfg_file!r} not found ({cfg_path})")
    base = rc.default_config_path()
    doc = rc._read(base)
    sources = [str(base)]
    layers = [(rc.preset_path(preset), None)] if preset else []
    if cfg_path:
        layers.append((cfg_path, None))
    inline = {k: entry[k] for k in ("tracking", "mbmbt") if k in entry}
    for k, v in inline.items():
        if not isinstance(v, dict):
            raise InputError(f"{src}: {where}: '{k}' must be a table ([{where}.{k}])")
    if inline:
        layers.append((None, inline))
    cfg = rc.config_from_dict(doc, str(base))
    for p, d in layers:
        doc = rc._merge(doc, rc._read(p) if p is not None else d)
        cfg = rc.config_from_dict(doc, str(p) if p is not None else f"{src}: {where}")
        sources.append(str(p) if p is not None else f"{src}:{where}")
    cfg = replace(cfg, sources=tuple(sources))
    if cfg.tracking.optimizer == "ga":
        cfg = cfg.with_optimizer("ga")
    return cfg.with_optimizer(optimizer)


def _sanitize(s: str) -> str:
    return _SAFE.sub("_", s).strip("._") or "_"


def load_study(path, *, check_trials: bool = True) -> Study:
    """Read and validate ``study.toml`` (module docstring) -> :class:`Study` with its task list.

    Every problem of the study file is an :class:`InputError` of one line naming the file and
    the entry (``trials[2]``, ``methods[0]``), raised before any work: unknown keys, missing
    labels, unknown methods / presets, config files that do not validate, trial paths or globs
    that match nothing, a side that contradicts the trial, two tasks with one output folder.
    With ``check_trials`` each trial.toml is parsed (its own errors are left to
    :func:`check_task_inputs`, so that one bad trial does not stop the others).
    """
    from core.runs.pipeline import METHODS
    p = Path(path)
    if p.is_dir():
        p = p / "study.toml"
    doc = read_toml(p, "study file")              # one-line errors naming the file
    src, root = str(p), p.resolve().parent
    for k in doc:
        if k not in _TOP_KEYS:
            raise InputError(f"{src}: unknown key '{k}' (known: {', '.join(sorted(_TOP_KEYS))})")
    if doc.get("format") != STUDY_FORMAT:
        raise InputError(f"{src}: format must be \"{STUDY_FORMAT}\", not {doc.get('format')!r}")
    name = _str_key(doc, "name", "study", src, default=p.stem)
    ms, ts = doc.get("methods"), doc.get("trials")
    if not isinstance(ms, list) or not ms or not all(isinstance(m, dict) for m in ms):
        raise InputError(f"{src}: needs at least one [[methods]] table")
    if not isinstance(ts, list) or not ts or not all(isinstance(t, dict) for t in ts):
        raise InputError(f"{src}: needs at least one [[trials]] table")
    methods: dict[str, StudyMethod] = {}
    for k, m in enumerate(ms):
        where = f"methods[{k}]"
        for key in m:
            if key not in _METHOD_KEYS:
                raise InputError(f"{src}: {where}: unknown key '{key}' (known: {', '.join(sorted(_METHOD_KEYS))})")
        method = _str_key(m, "method", where, src, required=True)
        if method not in METHODS:
            raise InputError(f"{src}: {where}: unknown method {method!r} (choose {', '.join(METHODS)})")
        mname = _str_key(m, "name", where, src, default=method)
        if mname in methods:
            raise InputError(f"{src}: {where}: method name {mname!r} used twice (give each a different 'name')")
        bones = _str_list(m, "bones", where, src)
        if method == "mbmbt" and bones is not None and sorted(bones) != ["femur", "tibia"]:
            raise InputError(f"{src}: {where}: method mbmbt tracks femur and tibia together (bones {list(bones)})")
        cfg = resolve_method_config(m, root, where, src)
        methods[mname] = StudyMethod(mname, method, cfg, bones, m.get("preset"), m.get("config"), m.get("optimizer"))
    trials: list[StudyTrial] = []
    seen_paths: dict[Path, str] = {}
    for k, t in enumerate(ts):
        where = f"trials[{k}]"
        for key in t:
            if key not in _TRIAL_KEYS:
                raise InputError(f"{src}: {where}: unknown key '{key}' (known: {', '.join(sorted(_TRIAL_KEYS))})")
        pat = _str_key(t, "path", where, src, required=True)
        subject = _str_key(t, "subject", where, src, required=True)
        activity = _str_key(t, "activity", where, src, required=True)
        condition = _str_key(t, "condition", where, src, default="")
        side = _str_key(t, "side", where, src)
        if side is not None and side not in ("right", "left"):
            raise InputError(f"{src}: {where}: side must be \"right\" or \"left\", not {side!r}")
        label = _str_key(t, "label", where, src)
        init = _str_key(t, "init", where, src, default="init")
        mnames = _str_list(t, "methods", where, src) or tuple(methods)
        for mn in mnames:
            if mn not in methods:
                raise InputError(f"{src}: {where}: unknown method {mn!r} (study methods: {', '.join(methods)})")
        full = pat if os.path.isabs(pat) else str(root / pat)
        hits = sorted(glob.glob(full, recursive=True)) if glob.has_magic(pat) else ([full] if os.path.exists(full)
                                                                                   else [])
        if not hits:
            raise InputError(f"{src}: {where}: path {pat!r} matches no trial" + ("" if glob.has_magic(pat) else
                                                                                  f" ({full} not found)"))
        if label is not None and len(hits) > 1:
            raise InputError(f"{src}: {where}: 'label' names one trial but {pat!r} matches {len(hits)}")
        for h in hits:
            tp = Path(h).resolve()
            if tp.is_dir():
                if not (tp / "trial.toml").is_file():
                    raise InputError(f"{src}: {where}: {tp} has no trial.toml")
                tp = tp / "trial.toml"
            if tp in seen_paths:
                raise InputError(f"{src}: {where}: trial {tp} is already listed by {seen_paths[tp]}")
            seen_paths[tp] = where
            init_dir = Path(init) if os.path.isabs(init) else (tp.parent / init)
            trials.append(StudyTrial(where, tp, init_dir.resolve(), subject, activity, condition, side, label,
                                     mnames))
    study = Study(p.resolve(), name, methods, trials)
    study.tasks = _tasks(study, src, check_trials)
    return study


def _trial_name_and_side(st: StudyTrial, src: str) -> tuple[str | None, str | None]:
    """(name, side) read from the trial file (None, None where it does not parse: a task error later)."""
    try:
        from core.io.trial import load_trial
        tr = load_trial(st.trial_path)
    except InputError:
        return None, None
    return tr.name, tr.side


def _tasks(study: Study, src: str, check_trials: bool) -> list[StudyTask]:
    tasks, ids = [], {}
    for st in study.trials:
        name, side = _trial_name_and_side(st, src) if check_trials else (None, None)
        if st.side is not None and side is not None and st.side != side:
            raise InputError(f"{src}: {st.entry}: side {st.side!r} but {st.trial_path} says {side!r}")
        label = st.label or name or st.trial_path.parent.name
        for mn in st.methods:
            m = study.methods[mn]
            tid = "/".join(_sanitize(x) for x in (st.subject, st.activity, st.condition or "-", label, m.name))
            if tid in ids:
                raise InputError(f"{src}: {st.entry}: trial {label!r} of subject {st.subject!r}, activity "
                                 f"{st.activity!r} is also in {ids[tid]} (give each a different 'label')")
            ids[tid] = st.entry
            tasks.append(StudyTask(tid, st, m, label, st.side or side or ""))
    return tasks


# --- inputs and hashes ----------------------------------------------------------------------
_hash_cache: dict = {}


def hash_file(path) -> str:
    """sha256 hex digest of a file's content (cached by path, size and modification time)."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _hash_cache:
        with open(p, "rb") as fh:
            _hash_cache[key] = hashlib.file_digest(fh, "sha256").hexdigest()
    return _hash_cache[key]


def _files_under(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(q for q in p.rglob("*") if q.is_file())
    return [p] if p.is_file() else []


def input_files(trial) -> list[Path]:
    """Every file a run of ``trial`` reads: the trial file (and an Autoscoper cfg's sidecar),
    calibrations, frames (every file of a frames folder), volumes (every file of a DICOM
    folder), masks and meshes. Sorted, no duplicates."""
    paths = [Path(trial.path)]
    side = Path(trial.path).with_suffix(".kneetrack.toml")
    if side.is_file():
        paths.append(side)
    for c in trial.cameras:
        paths += _files_under(Path(c.calibration_path)) + _files_under(Path(c.frames_path))
    for b in trial.bones:
        for q in (b.volume_path, b.mask_path, b.mesh_path):
            if q is not None:
                paths += _files_under(Path(q))
    return sorted(set(p.resolve() for p in paths))


def _rel(p: Path, root: Path) -> str:
    try:
        return p.resolve().relative_to(root).as_posix()
    except ValueError:
        return str(p.resolve())


def check_task_inputs(task: StudyTask):
    """Load the task's trial and check the run's inputs; -> (trial, bones, {file: sha256}, {bone: sha256}).

    Raises the one-line :class:`InputError` of a bad trial, a missing initial guess, an
    unknown bone: that task fails, the others run.
    """
    from core.io.trial import load_trial
    from core.runs.pipeline import check_run, read_init_poses
    trial = load_trial(task.trial.trial_path)
    bones, _ = check_run(trial, task.method.method, list(task.method.bones) if task.method.bones else None, None)
    read_init_poses(task.trial.init_dir, bones, trial.timeline().n_instants, trial=trial)
    root = Path(trial.root).resolve()
    files = {_rel(p, root): hash_file(p) for p in input_files(trial)}
    init = {b: hash_file(task.trial.init_dir / f"{b}.tra") for b in bones}
    return trial, bones, files, init


def config_document(cfg) -> dict:
    """The full resolved configuration as a JSON-able dict (``[tracking]``, ``[mbmbt]``; no sources)."""
    d = dataclasses.asdict(cfg)
    d.pop("sources", None)
    return json.loads(json.dumps(d, default=list))


def batch_config(cfg):
    """The configuration a batch task runs: ``processes = 1`` (the cluster supplies the parallelism;
    the poses equal those of two processes, README)."""
    return replace(cfg, tracking=replace(cfg.tracking, processes=1), mbmbt=replace(cfg.mbmbt, processes=1))


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def task_hash(method: str, bones, config_doc: dict, files: dict, init: dict) -> str:
    """Content hash of a task's inputs and parameters (what ``--resume`` compares)."""
    return _sha({"format": "kneetrack-batch-task/1", "method": method, "bones": list(bones), "config": config_doc,
                 "files": files, "init": init})


def task_complete(task_dir, current_hash: str) -> bool:
    """Whether ``task_dir`` holds a finished run of the task whose hash is ``current_hash``."""
    p = Path(task_dir) / PROVENANCE_NAME
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if rec.get("status") != "ok" or rec.get("task_sha256") != current_hash:
        return False
    outs = rec.get("outputs") or {}
    try:
        return bool(outs) and all(hash_file(Path(task_dir) / rel) == h for rel, h in outs.items())
    except OSError:
        return False


# --- provenance --------------------------------------------------------------------------------
def kneetrack_version() -> str:
    """The installed kneetrack version (package metadata)."""
    try:
        from importlib.metadata import version
        return version("kneetrack")
    except Exception:  # noqa: BLE001 - not installed as a package
        return "unknown"


def git_commit() -> str | None:
    """The commit of the source tree the code runs from, read from its ``.git`` files (None: not a checkout).

    Reads ``HEAD`` and the ref it names (loose or packed); it does not run git, so it cannot
    say whether the working tree has uncommitted changes.
    """
    here = Path(__file__).resolve().parent
    for d in [here, *here.parents]:
        g = d / ".git"
        if g.is_file():                       # a worktree: "gitdir: PATH"
            txt = g.read_text().strip()
            if txt.startswith("gitdir:"):
                g = (d / txt.split(":", 1)[1].strip()).resolve()
        if g.is_dir():
            try:
                head = (g / "HEAD").read_text().strip()
                if not head.startswith("ref:"):
                    return head or None
                ref = head.split(":", 1)[1].strip()
                common = g
                if (g / "commondir").is_file():
                    common = (g / (g / "commondir").read_text().strip()).resolve()
                for base in (g, common):
                    if (base / ref).is_file():
                        return (base / ref).read_text().strip()
                for base in (g, common):
                    pr = base / "packed-refs"
                    if pr.is_file():
                        for ln in pr.read_text().splitlines():
                            parts = ln.split()
                            if len(parts) == 2 and parts[1] == ref:
                                return parts[0]
            except OSError:
                return None
            return None
    return None


def machine_info() -> dict:
    """Where a task ran: host, OS, Python, CPUs, load average, numba threads, the dask worker."""
    info = {"host": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "pid": os.getpid()}
    try:
        info["loadavg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    try:
        import numba
        info["numba_threads"] = numba.get_num_threads()
    except Exception:  # noqa: BLE001
        pass
    try:
        from distributed import get_worker
        info["dask_worker"] = get_worker().address
    except Exception:  # noqa: BLE001 - not on a dask worker
        pass
    return info


def _utc() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def task_spec(task: StudyTask, out_dir: Path, *, files: dict, init: dict, bones, threads: int = 1) -> dict:
    """The picklable description of a task a worker runs (:func:`run_task`)."""
    cfg = batch_config(task.method.config)
    doc = config_document(cfg)
    return {"task_id": task.task_id, "labels": task.labels(), "method": task.method.method,
            "bones": list(bones), "trial_path": str(task.trial.trial_path), "init_dir": str(task.trial.init_dir),
            "out_dir": str(Path(out_dir).resolve() / "tasks" / task.rel_dir), "config": cfg, "config_doc": doc,
            "config_sources": list(task.method.config.sources), "files": files, "init": init,
            "task_sha256": task_hash(task.method.method, bones, doc, files, init), "threads": int(threads)}


def run_task(spec: dict) -> dict:
    """Run one study task (on a dask worker or in this process); never raises for a task's failure.

    Tracks the trial with :func:`core.runs.pipeline.track_trial` (the ``kneetrack track`` path,
    ``processes = 1``, ``spec['threads']`` numba threads), then writes ``provenance.json`` beside
    the outputs. Returns ``{'task_id', 'status': 'ok' | 'failed', 'error': one line | None,
    'wall_s', 'provenance'}``.
    """
    t0, c0, start = time.perf_counter(), time.thread_time(), _utc()
    out_dir = Path(spec["out_dir"])
    outcome = {"task_id": spec["task_id"], "status": "failed", "error": None, "wall_s": 0.0, "provenance": None}
    try:
        from core.threads import limit_blas_threads
        limit_blas_threads()
        from core.io.trial import load_trial
        from core.registration.helper_process import numba_threads
        from core.runs.pipeline import track_trial
        (out_dir / PROVENANCE_NAME).unlink(missing_ok=True)     # incomplete until the record is written again
        with numba_threads(spec.get("threads", 1)):
            import numba
            threads_used = numba.get_num_threads()
            trial = load_trial(spec["trial_path"])
            summary = track_trial(trial, Path(spec["init_dir"]), out_dir, spec["config"], method=spec["method"],
                                  bones=spec["bones"], force=True)
        res = summary.result
        if res.interrupted:
            raise InputError(f"{spec['trial_path']}: run interrupted")
        outputs = {q.relative_to(out_dir).as_posix(): hash_file(q) for q in sorted(out_dir.rglob("*"))
                   if q.is_file() and q.name != PROVENANCE_NAME and not q.name.startswith(".")}
        n_done = len(res.tracked())
        wall = time.perf_counter() - t0
        rec = {"format": "kneetrack-provenance/1", "status": "ok", "task_id": spec["task_id"], **spec["labels"],
               "trial_method": spec["method"], "bones": spec["bones"], "task_sha256": spec["task_sha256"],
               "kneetrack_version": kneetrack_version(), "git_commit": git_commit(),
               "config_sha256": _sha(spec["config_doc"]), "config": spec["config_doc"],
               "config_sources": spec["config_sources"],
               "inputs": {"trial": spec["trial_path"], "init_dir": spec["init_dir"],
                          "inputs_sha256": _sha({"files": spec["files"], "init": spec["init"]}),
                          "files": spec["files"], "init": spec["init"]},
               "outputs": outputs,
               "timings": {"start_utc": start, "end_utc": _utc(), "wall_s": round(wall, 3),
                           "cpu_s": round(time.thread_time() - c0, 3),
                           "tracking_wall_s": round(res.wall_s, 3),
                           "confidence_wall_s": round(res.confidence_wall_s, 3), "instants_tracked": n_done,
                           "s_per_instant": round(res.wall_s / max(n_done, 1), 4)},
               "machine": {**machine_info(), "numba_threads": threads_used}}
        atomic_write_text(out_dir / PROVENANCE_NAME, json.dumps(rec, indent=1) + "\n", overwrite=True)
        outcome.update(status="ok", provenance=rec)
    except InputError as exc:
        outcome["error"] = str(exc).splitlines()[0] if str(exc) else "input error"
    except Exception as exc:  # noqa: BLE001 - a task's failure is reported, the study goes on
        msg = str(exc).splitlines()[0] if str(exc) else ""
        outcome["error"] = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
    outcome["wall_s"] = time.perf_counter() - t0
    return outcome


# --- merging --------------------------------------------------------------------------------
#: Columns of the study's long table, in order; ligament ``<name>_length_mm`` and ``score_<bone>``
#: columns (the union over the tasks) go where the ``*`` entries stand.
MERGED_COLUMNS = ("subject", "side", "activity", "condition", "trial", "method", "instant", "time_s", "time_norm",
                  *KINEMATICS_DOFS, "*ligaments", "*scores", "suspect", "suspect_reason",
                  "kneetrack_version", "git_commit", "task_sha256", "config_sha256", "inputs_sha256", "task_id")

_TEXT = {"subject", "side", "activity", "condition", "trial", "method", "suspect_reason", "kneetrack_version",
         "git_commit", "task_sha256", "config_sha256", "inputs_sha256", "task_id"}


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.reader(fh) if r]
    head = rows[0]
    data = np.array([[float(c) if c.strip() else np.nan for c in r] for r in rows[1:]], float).reshape(-1, len(head))
    return head, data


def _task_rows(task_dir: Path, rec: dict) -> dict[str, list]:
    """Per-instant rows of one finished task, from its output files (column -> values)."""
    from core.analysis.review import suspect_instants
    from core.io.timeline import read_timeline_csv
    from core.io.tra import read_tra
    times, tl = read_timeline_csv(task_dir / "timeline.csv")
    n = len(times)
    bones = rec["bones"]
    cols: dict[str, list] = {}
    for k in ("subject", "side", "activity", "condition", "trial", "method"):
        cols[k] = [rec[k]] * n
    cols["instant"] = list(range(n))
    cols["time_s"] = list(times)
    span = times[-1] - times[0] if n > 1 else 0.0
    cols["time_norm"] = list((times - times[0]) / span) if span > 0 else [0.0] * n
    kin = {}
    if (task_dir / "kinematics.csv").is_file():
        head, data = _read_csv(task_dir / "kinematics.csv")
        idx = data[:, head.index("index")].astype(int)
        for d in KINEMATICS_DOFS:
            v = np.full(n, np.nan)
            v[idx] = data[:, head.index(d)]
            kin[d] = v
    for d in KINEMATICS_DOFS:
        cols[d] = list(kin.get(d, np.full(n, np.nan)))
    if (task_dir / "ligaments.csv").is_file():
        head, data = _read_csv(task_dir / "ligaments.csv")
        idx = data[:, head.index("index")].astype(int)
        for j, h in enumerate(head):
            if h.endswith("_length_mm"):
                v = np.full(n, np.nan)
                v[idx] = data[:, j]
                cols[h] = list(v)
    scores = {b: tl[f"score_{b}"] for b in bones if f"score_{b}" in tl}
    for b, s in scores.items():
        cols[f"score_{b}"] = list(s)
    poses = {b: read_tra(task_dir / f"{b}.tra", n_instants=n) for b in bones if (task_dir / f"{b}.tra").is_file()}
    conf = {}
    from core.analysis.confidence import COLUMNS as CONF
    for b in bones:
        got = {c: tl[f"{c}_{b}"] for c in CONF if f"{c}_{b}" in tl}
        if got:
            conf[b] = got
    reasons: dict[int, list[str]] = {}
    for s in suspect_instants(scores, poses, confidence=conf or None):
        reasons.setdefault(s.index, []).append(f"{s.bone}: {s.reason}")
    cols["suspect"] = [i in reasons for i in range(n)]
    cols["suspect_reason"] = ["; ".join(reasons.get(i, [])) for i in range(n)]
    for k in ("kneetrack_version", "git_commit", "task_sha256", "config_sha256", "task_id"):
        cols[k] = [rec.get(k) or ""] * n
    cols["inputs_sha256"] = [rec["inputs"]["inputs_sha256"]] * n
    return cols


def merge_study(out_dir, task_ids) -> dict[str, list]:
    """The study's long table (column -> values) from the finished tasks' output folders, in ``task_ids`` order.

    One row per (task, instant): labels, instant, ``time_s``, ``time_norm`` (0 at the trial's
    first instant, 1 at its last), the six joint coordinates, ligament lengths, ``score_<bone>``,
    ``suspect`` (:func:`core.analysis.review.suspect_instants` on the task's scores, poses and
    confidence figures) with its reasons, and the task's provenance hashes. Columns a task lacks are NaN / ''.
    """
    parts = []
    for tid in task_ids:
        d = Path(out_dir) / "tasks" / tid
        rec = json.loads((d / PROVENANCE_NAME).read_text(encoding="utf-8"))
        parts.append(_task_rows(d, rec))
    names: list[str] = []
    for c in MERGED_COLUMNS:
        if c == "*ligaments":
            names += sorted({k for p in parts for k in p if k.endswith("_length_mm")})
        elif c == "*scores":
            names += sorted({k for p in parts for k in p if k.startswith("score_")})
        else:
            names.append(c)
    out: dict[str, list] = {c: [] for c in names}
    for p in parts:
        n = len(p["instant"])
        for c in names:
            out[c] += p.get(c, [("" if c in _TEXT else np.nan)] * n)
    return out


def _csv_cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "NaN" if not np.isfinite(v) else f"{float(v):.6f}"
    return str(v)


def write_merged(table: dict[str, list], out_dir, *, stem: str = "study_kinematics") -> list[Path]:
    """Write the long table as ``<stem>.csv`` and ``<stem>.parquet`` in ``out_dir`` (atomic); the files."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(table)
    w.writerow(names)
    n = len(table[names[0]]) if names else 0
    for i in range(n):
        w.writerow([_csv_cell(table[c][i]) for c in names])
    csv_path, pq_path = out_dir / f"{stem}.csv", out_dir / f"{stem}.parquet"
    atomic_write_text(csv_path, buf.getvalue(), overwrite=True)
    arrays = {}
    for c in names:
        if c in _TEXT:
            arrays[c] = pa.array([str(v) for v in table[c]], pa.string())
        elif c == "suspect":
            arrays[c] = pa.array([bool(v) for v in table[c]], pa.bool_())
        elif c == "instant":
            arrays[c] = pa.array([int(v) for v in table[c]], pa.int64())
        else:
            arrays[c] = pa.array(np.asarray(table[c], float), pa.float64())
    with atomic_path(pq_path, overwrite=True) as tmp:
        pq.write_table(pa.table(arrays), tmp)
    return [csv_path, pq_path]


