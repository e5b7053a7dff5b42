"""Run a study's tasks on dask.distributed (``kneetrack batch``).

Each (trial, method) task is one call of :func:`core.runs.study.run_task` on a worker: one
process, ``processes = 1`` inside the task and one numba thread (the cluster supplies the
parallelism; no nested pools). By default a :class:`distributed.LocalCluster` of
``workers`` processes (default: the CPUs this process may use) with one thread each; with
``scheduler`` an existing cluster (``dask scheduler`` + ``dask worker``): the same code, the
workers need the kneetrack package and read/write access to the trials and OUT_DIR by the
same paths.

:func:`run_study` is the whole batch: inputs checked and hashed here (a bad trial fails as its
task, the others run), complete tasks skipped with ``resume``, the rest run on the cluster,
then the per-task status, the merged long table (CSV + Parquet) and the study provenance
written into OUT_DIR.
"""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_write_text
from core.runs.study import (PROVENANCE_NAME, Study, check_task_inputs, git_commit, kneetrack_version, machine_info,
                             merge_study, run_task, task_complete, task_spec, write_merged)

__all__ = ["TaskStatus", "BatchResult", "run_study", "run_specs", "default_workers", "WORKER_ENV"]

#: Environment of LocalCluster workers: one numba / BLAS thread each (set before numba loads).
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def default_workers() -> int:
    """Workers of the default LocalCluster: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclass
class TaskStatus:
    """What happened to one task: 'ok' | 'skipped' (complete and unchanged, ``--resume``) | 'failed'."""

    task_id: str
    labels: dict
    status: str
    error: str | None = None
    wall_s: float = 0.0
    worker: str | None = None
    provenance: dict | None = None

    def line(self) -> str:
        if self.status == "failed":
            return f"FAILED  {self.task_id}: {self.error}"
        if self.status == "skipped":
            return f"skipped {self.task_id} (complete, inputs and parameters unchanged)"
        return f"ok      {self.task_id} ({self.wall_s:.1f} s)"


@dataclass
class BatchResult:
    """A finished batch: one :class:`TaskStatus` per task, the files written, wall time, cluster."""

    statuses: list[TaskStatus]
    files: list[Path] = field(default_factory=list)
    wall_s: float = 0.0
    cluster: str = ""
    table: dict | None = None

    def count(self, status: str) -> int:
        return sum(s.status == status for s in self.statuses)


def run_specs(specs: list[dict], *, scheduler: str | None = None, workers: int | None = None, threads: int = 1,
              on_done: Callable[[dict], None] | None = None, on_cluster: Callable[[str], None] | None = None
              ) -> list[dict]:
    """Run task specs on dask.distributed; one outcome dict per spec (order of ``specs``).

    LocalCluster workers start with ``threads`` numba threads (:data:`WORKER_ENV`). A task's own
    failure comes back as its outcome; a worker that dies is reported as that
    task's failure (one line) too. ``on_done(outcome)`` is called as each finishes.
    """
    from distributed import Client, LocalCluster, as_completed
    if not specs:
        return []
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({str(exc).splitlines()[0]})") from None
        where = f"scheduler {scheduler} ({len(client.scheduler_info().get('workers', {}))} worker(s))"
    else:
        n = workers or default_workers()
        env = dict(WORKER_ENV, NUMBA_NUM_THREADS=str(int(threads)))
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=env, silence_logs=logging.ERROR)
        client = Client(cluster)
        where = f"LocalCluster ({n} worker process(es), 1 thread each)"
    if on_cluster:
        on_cluster(where)
    out: dict[str, dict] = {}
    try:
        futs = {client.submit(run_task, s, key=f"kneetrack-task-{s['task_sha256'][:12]}-{k}", pure=False): s
                for k, s in enumerate(specs)}
        for f in as_completed(futs):
            s = futs[f]
            if f.status == "finished":
                o = f.result()
            else:
                exc = f.exception()
                msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                o = {"task_id": s["task_id"], "status": "failed", "error": f"worker failed: {msg}", "wall_s": 0.0,
                     "provenance": None}
            out[s["task_id"]] = o
            if on_done:
                on_done(o)
    except BaseException:
        for f in list(futs):
            f.cancel()
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [out[s["task_id"]] for s in specs]


def _check_out_dir(out_dir: Path, resume: bool, force: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if resume or force:
        return
    old = list((out_dir / "tasks").rglob(PROVENANCE_NAME)) if (out_dir / "tasks").is_dir() else []
    if old:
        raise OutputExistsError(f"{out_dir}: holds the outputs of {len(old)} task(s) (use --resume to run only "
                                f"what changed, or --force to run everything again)")


def run_study(study: Study, out_dir, *, scheduler: str | None = None, workers: int | None = None,
              threads: int = 1, resume: bool = False, force: bool = False,
              on_event: Callable[[str, object], None] | None = None) -> BatchResult:
    """Run every task of ``study`` and write OUT_DIR (module docstring; README "Studies").

    ``on_event(kind, payload)``: ('cluster', description), ('planned', list of TaskStatus
    already decided: input failures and skipped tasks), ('total', number of tasks to run),
    ('done', TaskStatus) as each task finishes.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, resume, force)
    emit = on_event or (lambda kind, payload: None)
    statuses: dict[str, TaskStatus] = {}
    specs = []
    for task in study.tasks:
        try:
            _, bones, files, init = check_task_inputs(task)
        except InputError as exc:
            statuses[task.task_id] = TaskStatus(task.task_id, task.labels(), "failed", str(exc).splitlines()[0])
            continue
        spec = task_spec(task, out_dir, files=files, init=init, bones=bones, threads=threads)
        if resume and not force and task_complete(spec["out_dir"], spec["task_sha256"]):
            rec = json.loads((Path(spec["out_dir"]) / PROVENANCE_NAME).read_text(encoding="utf-8"))
            statuses[task.task_id] = TaskStatus(task.task_id, task.labels(), "skipped", provenance=rec)
            continue
        specs.append(spec)
    emit("planned", [statuses[t.task_id] for t in study.tasks if t.task_id in statuses])
    emit("total", len(specs))
    labels = {t.task_id: t.labels() for t in study.tasks}
    cluster = ""

    def done(o: dict) -> None:
        prov = o.get("provenance") or {}
        st = TaskStatus(o["task_id"], labels[o["task_id"]], o["status"], o.get("error"), o.get("wall_s", 0.0),
                        (prov.get("machine") or {}).get("dask_worker"), prov or None)
        statuses[o["task_id"]] = st
        emit("done", st)

    def on_cluster(desc: str) -> None:
        nonlocal cluster
        cluster = desc
        emit("cluster", desc)

    out_dir.mkdir(parents=True, exist_ok=True)
    run_specs(specs, scheduler=scheduler, workers=workers, threads=threads, on_done=done, on_cluster=on_cluster)
    ordered = [statuses[t.task_id] for t in study.tasks]
    good = [s.task_id for s in ordered if s.status in ("ok", "skipped")]
    files = []
    table = merge_study(out_dir, good) if good else None
    if table is not None:
        files += write_merged(table, out_dir)
    files.append(_write_status(out_dir, ordered))
    files.append(_write_study_provenance(study, out_dir, ordered, cluster, time.perf_counter() - t0))
    return BatchResult(ordered, files, time.perf_counter() - t0, cluster, table)


def _write_status(out_dir: Path, statuses: list[TaskStatus]) -> Path:
    import csv
    import io
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["task_id", "subject", "side", "activity", "condition", "trial", "method", "status", "error",
                "wall_s", "worker"])
    for s in statuses:
        L = s.labels
        w.writerow([s.task_id, L["subject"], L["side"], L["activity"], L["condition"], L["trial"], L["method"],
                    s.status, s.error or "", f"{s.wall_s:.3f}", s.worker or ""])
    p = out_dir / "study_status.csv"
    atomic_write_text(p, buf.getvalue(), overwrite=True)
    return p


def _write_study_provenance(study: Study, out_dir: Path, statuses: list[TaskStatus], cluster: str,
                            wall_s: float) -> Path:
    rec = {"format": "kneetrack-study-provenance/1", "study": str(study.path), "name": study.name,
           "kneetrack_version": kneetrack_version(), "git_commit": git_commit(), "cluster": cluster,
           "client_machine": machine_info(), "wall_s": round(wall_s, 3),
           "tasks": [{"task_id": s.task_id, **s.labels, "status": s.status, "error": s.error,
                      "record": f"tasks/{s.task_id}/{PROVENANCE_NAME}" if s.status != "failed" else None,
                      "task_sha256": (s.provenance or {}).get("task_sha256")} for s in statuses]}
    p = out_dir / "study_provenance.json"
    atomic_write_text(p, json.dumps(rec, indent=1) + "\n", overwrite=True)
    return p
