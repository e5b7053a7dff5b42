"""Kill a real ``kneetrack track --force`` run at random moments; the output folder must always be
either the complete old run or the complete new run (issue 19).

Setup: a small single-plane phantom (``--size`` px, ``--frames`` frames); run A (the "old" results,
one schedule) and run B (the "new" results, another schedule, so that A and B differ) are made once,
uninterrupted. Then, ``--kills`` times: OUT := a copy of A; start the B run with ``--force``; after a
random delay send SIGINT or SIGKILL (alternately); wait; check OUT. Delays (T = the shorter of the two
reference runs): half uniform in 10-90 % of T, half in 60-100 % (where the outputs are written and
committed); the machine's load varies, so some runs finish before the signal (reported).

Checks after every kill: OUT holds exactly A's or exactly B's files (poses, kinematics and ligament
files byte for byte; timeline.csv without its wall-time ``seconds_*`` columns; run.json's checksums
match); no other folder is left beside it except ``OUT.partial`` (SIGINT: a complete partial run,
its manifest's checksums matching) and, after SIGKILL, temporary folders that the next run removes;
SIGINT exits 130. Prints the tally. The machine is shared: timings are not the point here.

    python benchmarks/bench_kill.py [--kills 24] [--frames 3] [--size 64] [--seed 0] [--workdir DIR]
"""
from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.io.timeline import read_timeline_csv  # noqa: E402
from core.runs.outputs import partial_dir, recover, verify_folder  # noqa: E402

SCHEDULE = """
[tracking]
processes = 1
confidence = false
single_view_levels = []
multi_view_levels = []
keyframe_final_levels = []
seed = {seed}

[[tracking.keyframe_levels]]
scale = 0.5
optimizer = "lm"
max_evals = {evals}
box_frac = 0.5
drr_method = "splat"

[[tracking.levels]]
scale = 0.5
optimizer = "lm"
max_evals = {evals}
box_frac = 0.2
drr_method = "splat"
"""


def track_cmd(d: Path, out: Path, cfg: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "app.cli", "track", str(d / "trial"), "--init", str(d / "init"),
            "--out", str(out), "--quiet", "--config", str(cfg), *extra]


def content(folder: Path) -> dict:
    """What identifies a run's results: every file's bytes, timeline.csv without wall times, no manifest."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(folder).as_posix()
        if rel == "run.json":
            continue
        if rel == "timeline.csv":
            _, cols = read_timeline_csv(p)
            out[rel] = {k: v.round(6).tolist() for k, v in cols.items() if not k.startswith("seconds_")}
        else:
            out[rel] = p.read_bytes()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=24)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=None)
    a = ap.parse_args()
    # started in the background (`cmd &`), this process ignores SIGINT and its children would inherit
    # that: give them the default (Python's KeyboardInterrupt), as a terminal's Ctrl-C would
    signal.signal(signal.SIGINT, signal.default_int_handler)
    rng = random.Random(a.seed)
    work = Path(a.workdir or tempfile.mkdtemp(prefix="bench_kill_"))
    work.mkdir(parents=True, exist_ok=True)
    d = work / "ph"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if not (d / "trial" / "trial.toml").is_file():
        subprocess.run([sys.executable, "-m", "app.cli", "phantom", str(d), "--views", "ml", "--frames",
                        str(a.frames), "--size", str(a.size), "--seed", "3", "--quiet", "--force"],
                       check=True, env=env, cwd=ROOT)
    cfg_a, cfg_b = work / "a.toml", work / "b.toml"
    cfg_a.write_text(SCHEDULE.format(seed=0, evals=3))
    cfg_b.write_text(SCHEDULE.format(seed=1, evals=4))
    ref_a, ref_b = work / "A", work / "B"
    t_run = []
    for ref, cfg in ((ref_a, cfg_a), (ref_b, cfg_b)):
        shutil.rmtree(ref, ignore_errors=True)
        t0 = time.perf_counter()
        subprocess.run(track_cmd(d, ref, cfg), check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
        t_run.append(time.perf_counter() - t0)
    A, B = content(ref_a), content(ref_b)
    assert A != B, "the two schedules gave the same results: the test could not tell them apart"
    T = min(t_run)
    print(f"phantom {a.frames} frames at {a.size} px; full runs A / B {t_run[0]:.1f} / {t_run[1]:.1f} s wall; "
          f"load {os.getloadavg()}")
    tally = {"old": 0, "new": 0, "bad": 0}
    by_sig = {"SIGINT": {"old": 0, "new": 0}, "SIGKILL": {"old": 0, "new": 0}}
    partial_ok = partial_seen = rc_ok = signalled = 0
    out = work / "OUT"
    for k in range(a.kills):
        sig = signal.SIGINT if k % 2 == 0 else signal.SIGKILL
        delay = rng.uniform(0.1 * T, 0.9 * T) if k % 4 < 2 else rng.uniform(0.6 * T, 1.0 * T)
        for p in list(work.glob(".OUT*")) + [out, partial_dir(out)]:
            shutil.rmtree(p, ignore_errors=True)
        shutil.copytree(ref_a, out)
        proc = subprocess.Popen(track_cmd(d, out, cfg_b, "--force"), env=env, cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        finished_first = proc.poll() is not None
        if not finished_first:
            proc.send_signal(sig)
            signalled += 1
        _, err = proc.communicate()
        rc = proc.returncode
        recover(out)                      # what the next run (or a reader) does first
        got = content(out) if out.is_dir() else None
        try:
            verify_folder(out)
            manifest_ok = True
        except Exception as exc:          # noqa: BLE001  (reported below)
            manifest_ok, err = False, f"{err} manifest: {exc}"
        which = "old" if got == A else "new" if got == B else "bad"
        if not manifest_ok:
            which = "bad"
        tally[which] += 1
        if which != "bad":
            by_sig[sig.name][which] += 1
        part = partial_dir(out)
        if part.is_dir():
            partial_seen += 1
            try:
                partial_ok += verify_folder(part)["status"] == "partial"
            except Exception:             # noqa: BLE001
                pass
        expect_rc = 0 if finished_first else (130 if sig == signal.SIGINT else -9)
        # -2: SIGINT while Python starts or exits (before main() / after the commit): the interpreter ends
        # by the signal itself, which a shell reports as 130 too
        rc_ok += rc in (expect_rc, 0) or (sig == signal.SIGINT and rc == -2)
        last = (err.strip().splitlines() or [""])[-1][:90]
        if which == "bad" or rc not in (0, 130, -2, -9):
            (work / f"stderr_kill{k + 1}.txt").write_text(err)      # the whole story of an odd outcome
        print(f"kill {k + 1:2d}: {sig.name:7s} at {delay:6.2f} s{' (had finished)' if finished_first else ''}"
              f" -> rc {rc:4d}, OUT = {which}"
              f"{', partial kept' if part.is_dir() else ''}  {last}")
    left = [p.name for p in work.glob(".OUT*")]
    print(f"\n{a.kills} kills ({sum(by_sig['SIGINT'].values())} SIGINT, {sum(by_sig['SIGKILL'].values())} SIGKILL "
          f"classified): OUT complete old {tally['old']}, complete new {tally['new']}, anything else {tally['bad']}")
    print(f"  by signal: {by_sig}")
    print(f"  signals sent to a running process: {signalled} of {a.kills}")
    print(f"  partial folders seen {partial_seen}, of them complete partial runs {partial_ok}; "
          f"exit statuses as expected {rc_ok}/{a.kills}; temporary folders left after the last kill: {left or 'none'}")
    print(f"  machine: {os.cpu_count()} cores, load {os.getloadavg()}; work folder {work}")
    return 0 if tally["bad"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
