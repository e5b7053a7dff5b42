"""`kneetrack batch` at scale: 1 vs 2 workers, an external dask cluster, overhead per task, batch vs track.

Makes N small phantom trials (procedural knee, single plane, default 8 trials x 6 frames, 96 px,
1.2 mm voxels; seeds 1..N, half flexion, half lunge), a study of them with one method (a light
Gauss-Newton schedule, confidence off, so that a task takes seconds), then runs, each as a whole
`kneetrack batch` process:

1. `--workers 1` and `--workers 2` (LocalCluster): wall times and the speedup;
2. `--scheduler` against a separately started `dask scheduler` + `dask worker --nworkers 2
   --nthreads 1` (processes this script starts and stops): its merged table must be identical
   to the LocalCluster run's;
3. overhead per task: (batch wall with 1 worker - sum of the tasks' own wall times) / N, and
   inside each task the time outside the tracking (loading, kinematics export, provenance);
4. `kneetrack track` (two processes, as a user runs it) on trial 1 with the same config: its
   kinematics.csv must equal the batch task's byte for byte.

Prints the load average before and after each run, and each run's tasks' wall / CPU time: on a
shared machine the speedup is only meaningful when the load is low (with Linux's autogroup
scheduling one session's processes share one session's CPU share: more workers then get no
more CPU). Usage::

    python benchmarks/bench_batch.py [--trials 8] [--frames 6] [--size 96] [--work DIR] [--no-scheduler]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = """
[tracking]
confidence = false
single_view_levels = []
multi_view_levels = []
[[tracking.keyframe_levels]]
scale = 0.5
optimizer = "lm"
max_evals = 24
box_frac = 0.3
drr_method = "splat"
[[tracking.levels]]
scale = 0.5
optimizer = "lm"
max_evals = 12
box_frac = 0.25
drr_method = "splat"
"""


def load() -> str:
    return "load avg " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_study(work: Path, n: int, frames: int, size: int) -> Path:
    from core.phantom import write_phantom
    lines = ['format = "kneetrack-study/1"', 'name = "bench"', "[[methods]]", 'name = "light"',
             'method = "single"', 'config = "light.toml"']
    for k in range(1, n + 1):
        d = work / f"ph{k:02d}"
        motion = "flexion" if k % 2 else "lunge"
        if not (d / "trial" / "trial.toml").is_file():
            write_phantom(d, views="ml", n_frames=frames, seed=k, image_size_px=size, voxel_size_mm=1.2,
                          motion=motion)
        lines += ["[[trials]]", f'path = "ph{k:02d}/trial"', 'init = "../init"', f'subject = "S{(k + 1) // 2:02d}"',
                  f'activity = "{motion}"', f'label = "t{k:02d}"']
    (work / "light.toml").write_text(CONFIG)
    p = work / "study.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def batch(study: Path, out: Path, *extra: str) -> float:
    cmd = ["kneetrack", "batch", str(study), "--out", str(out), "--force", "--quiet", *extra]
    print(f"  $ {' '.join(cmd[1:])}   [{load()}]", flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"batch failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    print(f"    {wall:.1f} s wall   [{load()}]", flush=True)
    return wall


def task_records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "tasks").rglob("provenance.json"))]


def start_cluster(work: Path, n_workers: int):
    sched_file = work / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    log = open(work / "cluster.log", "w")
    sched = subprocess.Popen(["dask", "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                              "--no-dashboard"], stdout=log, stderr=log, env=env)
    for _ in range(300):
        if sched_file.is_file() and sched_file.stat().st_size:
            break
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    worker = subprocess.Popen(["dask", "worker", "--scheduler-file", str(sched_file), "--nworkers", str(n_workers),
                               "--nthreads", "1", "--no-dashboard"], stdout=log, stderr=log, env=env)
    from distributed import Client
    with Client(address, timeout="30s") as c:
        c.wait_for_workers(n_workers, timeout=120)
    return address, [worker, sched]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--work", default=None, help="working folder (kept; default: a temporary one, removed)")
    ap.add_argument("--no-scheduler", action="store_true", help="skip the external dask cluster run")
    args = ap.parse_args()
    from core.threads import limit_blas_threads
    limit_blas_threads()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.node()}, {os.cpu_count()} CPUs, {platform.platform()}; {load()}")
    print(f"data: {args.trials} procedural phantom trials (single plane, {args.frames} frames, {args.size} px, "
          f"1.2 mm voxels), one light single-body method; folder {work}")
    t0 = time.perf_counter()
    study = make_study(work, args.trials, args.frames, args.size)
    print(f"phantoms ready in {time.perf_counter() - t0:.1f} s")

    print("1. LocalCluster")
    w1 = batch(study, work / "out_w1", "--workers", "1")
    rec1 = task_records(work / "out_w1")
    w2 = batch(study, work / "out_w2", "--workers", "2")
    rec2 = task_records(work / "out_w2")
    print(f"   1 worker {w1:.1f} s, 2 workers {w2:.1f} s: speedup {w1 / w2:.2f}x")
    for name, recs in (("1 worker", rec1), ("2 workers", rec2)):
        wall = sum(r["timings"]["wall_s"] for r in recs)
        cpu = sum(r["timings"].get("cpu_s", float("nan")) for r in recs)
        print(f"   {name}: tasks' wall {wall:.1f} s, their CPU {cpu:.1f} s (wall / CPU {wall / cpu:.2f}: "
              f"1.0 = never waited for a core)")

    same_sched = None
    if not args.no_scheduler:
        print("2. external cluster: dask scheduler + dask worker --nworkers 2 --nthreads 1")
        address, procs = start_cluster(work, 2)
        try:
            ws = batch(study, work / "out_sched", "--scheduler", address)
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
        a = (work / "out_w2" / "study_kinematics.csv").read_bytes()
        b = (work / "out_sched" / "study_kinematics.csv").read_bytes()
        same_sched = a == b
        workers = {r["machine"].get("dask_worker") for r in task_records(work / "out_sched")}
        print(f"   {ws:.1f} s wall on {len(workers)} worker(s); merged table identical to the LocalCluster "
              f"run's: {same_sched}")

    print("3. overhead")
    task_walls = [r["timings"]["wall_s"] for r in rec1]
    track_walls = [r["timings"]["tracking_wall_s"] for r in rec1]
    n = len(rec1)
    print(f"   per task (1 worker): median task wall {statistics.median(task_walls):.2f} s, of which tracking "
          f"{statistics.median(track_walls):.2f} s (median; the rest: loading, kinematics export, provenance)")
    print(f"   batch overhead per task: ({w1:.1f} - {sum(task_walls):.1f}) / {n} = {(w1 - sum(task_walls)) / n:.2f} s "
          f"(cluster start, scheduling, merged table, report; whole process)")

    print("4. batch vs kneetrack track on trial 1 (same config; track runs its two processes)")
    out_t = work / "out_track"
    shutil.rmtree(out_t, ignore_errors=True)
    r = subprocess.run(["kneetrack", "track", str(work / "ph01" / "trial"), "--init", str(work / "ph01" / "init"),
                        "--out", str(out_t), "--config", str(work / "light.toml"), "--quiet"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"track failed: {r.stderr}")
    task_dir = next(p.parent for p in (work / "out_w1" / "tasks").rglob("provenance.json") if "t01" in str(p))
    same_kin = (out_t / "kinematics.csv").read_bytes() == (task_dir / "kinematics.csv").read_bytes()
    same_tra = all((out_t / f"{b}.tra").read_bytes() == (task_dir / f"{b}.tra").read_bytes()
                   for b in ("femur", "tibia"))
    print(f"   kinematics.csv identical: {same_kin}; femur.tra, tibia.tra identical: {same_tra}")
    print(f"summary: speedup {w1 / w2:.2f}x (1 -> 2 workers), scheduler run identical: {same_sched}, "
          f"batch == track: {same_kin and same_tra}; {load()}")
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
