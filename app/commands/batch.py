"""``kneetrack batch STUDY.toml --out DIR [--scheduler ADDRESS] [--workers N] [--resume]``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "batch", help="run a study (trials x methods) on dask.distributed, resumable, with a merged table and report",
        description="Run every (trial, method) of STUDY.toml as a task on dask.distributed (a LocalCluster by "
                    "default, or --scheduler ADDRESS) and write OUT_DIR/tasks/<subject>/<activity>/<condition>/"
                    "<trial>/<method>/ (the `kneetrack track` outputs + provenance.json), study_kinematics.csv / "
                    ".parquet (the long table), study_status.csv, study_provenance.json and study_report.html. "
                    "A failed task is reported and the others go on (exit status 1 if any failed).")
    p.add_argument("study", help="study.toml (format kneetrack-study/1; see the README, 'Studies')")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder of the study")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running dask scheduler (e.g. tcp://host:8786); default: a LocalCluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="LocalCluster worker processes (default: the CPUs available), one thread each")
    p.add_argument("--threads", type=int, default=1, metavar="T",
                   help="numba threads inside each task (default 1: the workers supply the parallelism)")
    p.add_argument("--resume", action="store_true",
                   help="skip tasks whose outputs are complete and whose inputs and parameters are unchanged "
                        "(content hashes)")
    p.add_argument("--force", action="store_true", help="run every task again, replacing earlier outputs")
    p.add_argument("--no-report", action="store_true", help="do not write study_report.html")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from core.errors import InputError
    from core.runs.batch import run_study
    from core.runs.study import load_study

    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if args.threads < 1:
        raise InputError(f"--threads must be >= 1, got {args.threads}")
    if args.scheduler and args.workers is not None:
        raise InputError("--workers sets up a LocalCluster; with --scheduler the cluster's own workers run")
    study = load_study(args.study)          # every study-file error here, before any work
    bar = None

    def say(text: str) -> None:
        if bar is not None:
            bar.write(text, file=sys.stderr)
        elif not args.quiet:
            print(text, file=sys.stderr)

    def on_event(kind, payload) -> None:
        nonlocal bar
        if kind == "cluster":
            say(f"batch: {payload}")
        elif kind == "planned":
            for st in payload:
                say(st.line())
        elif kind == "total" and not args.quiet:
            from tqdm import tqdm
            bar = tqdm(total=payload, desc=f"{study.name}", unit="task", file=sys.stderr, dynamic_ncols=True)
        elif kind == "done":
            say(payload.line())
            if bar is not None:
                bar.set_postfix_str(payload.task_id[-40:], refresh=False)
                bar.update(1)

    try:
        result = run_study(study, Path(args.out), scheduler=args.scheduler, workers=args.workers,
                           threads=args.threads, resume=args.resume, force=args.force, on_event=on_event)
    finally:
        if bar is not None:
            bar.close()
    files = list(result.files)
    if not args.no_report:
        from app.study_report import write_study_report
        files.append(write_study_report(Path(args.out), study.name, result.table, result.statuses))
    n_ok, n_skip, n_fail = result.count("ok"), result.count("skipped"), result.count("failed")
    print(f"study {study.name}: {len(result.statuses)} task(s): {n_ok} ran, {n_skip} skipped (unchanged), "
          f"{n_fail} failed; {result.wall_s:.1f} s wall on {result.cluster or 'no cluster (nothing to run)'}")
    for st in result.statuses:
        if st.status == "failed":
            print(st.line())
    for f in files:
        print(f"wrote {f}")
    return 1 if n_fail else 0
