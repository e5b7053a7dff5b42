"""GUI pace: nudge-to-paint and scrub latency with the 3D view on, the largest event-loop gap
while "Track forward" runs, and cancel latency.

Run under Xvfb (VTK inside Qt needs it)::

    xvfb-run -a -s "-screen 0 1920x1080x24" python benchmarks/bench_gui_nudge.py [--quick]

Two set-ups, each in a full main window (1366 x 768, 3D view on, the phantom's ligaments in it):

* ``512^2 single view``: a 512 px, 0.8 mm-voxel single-plane phantom (as the demo), 6 frames.
* ``1760^2 biplane``: the real Autoscoper sample radiographs (``../shared/data/autoscoper_sample``,
  1760 x 1760, two MayaCam calibrations) with the phantom's femur and tibia volumes placed where the
  two optical axes meet (the sample has no CT). Skipped when the folder is absent.

Measured, per set-up:

* nudge: a key press (the real key path: key filter -> state -> fsync'd journal record) until every
  radiograph view has rendered AND painted the new overlay and the 3D view has rendered the new pose
  (so the 3D update counts); 50 nudges, 30 ms apart (the accurate re-render after a pause is
  not triggered); median and 90th percentile.
* scrub: Right-arrow to the next instant (every instant holds a different pose) until the views,
  the 3D view and the plot cursor are updated; median over the steps.
* accurate re-render: after a pause, the ray-marched DRR is rendered in a worker; time until it
  is on screen, and the largest event-loop gap meanwhile.

Then on the 512 set-up: "Track forward" (the 'normal' preset) over 4 instants while a 5 ms timer
records the event loop's largest gap (the GUI thread is idle apart from what the run's results
cause), and cancel latency: Cancel pressed 3 s into a run, until the run reports it has stopped
(median of 3).

The last line reads ``nudge_ms=<median, worst of the two sizes> scrub_ms=<median> gap_ms=<largest>
cancel_ms=<median>``. The CPU is shared: the load average is printed with the figures.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("QT_QPA_PLATFORM", "xcb" if os.environ.get("DISPLAY") else "offscreen")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()
sys.path.insert(0, str(REPO / "tests" / "app"))

SAMPLE = REPO.parent / "shared" / "data" / "autoscoper_sample"


def real_biplane_trial(phantom_trial_dir: Path, out: Path) -> Path | None:
    """trial.toml: the Autoscoper sample's cameras and radiographs + the phantom's bone volumes."""
    if not (SAMPLE / "calibration").is_dir():
        return None
    from core.io.trial import write_trial_toml
    cams = []
    for k in (1, 2):
        cams.append({"name": f"cam0{k}", "calibration": str(SAMPLE / "calibration" / f"xr_calib_left_knee_cam0{k}.txt"),
                     "frames": str(SAMPLE / "radiographs" / f"cam0{k}"), "frame_rate_hz": 250.0,
                     "first_frame_time_s": 0.0, "frame_numbers": "names"})
    bones = [{"name": b, "volume": str(phantom_trial_dir / "volumes" / f"{b}.nii.gz"),
              "mesh": str(phantom_trial_dir / "models" / f"{b}.stl")} for b in ("femur", "tibia")]
    return write_trial_toml(out / "trial.toml", "autoscoper_sample_phantom_bones", "left", cams, bones,
                            overwrite=True)


def quick_knee_model(window, ligaments_csv: Path):
    import core.knee.model as km
    res = window.resources
    lig = km.load_ligament_endpoints(ligaments_csv)
    return km.build_knee_model(res.meshes["femur"], res.meshes["tibia"], window.state.side, np.eye(4),
                               T_femur_from_facs=res.acs["femur"], T_tibia_from_tacs=res.acs["tibia"],
                               ligaments=lig)


class Pump:
    """Process events until a condition holds (the benchmark's own loop, not the app's)."""

    def __init__(self, app):
        self.app = app

    def until(self, pred, timeout_s: float = 30.0) -> bool:
        t_end = time.perf_counter() + timeout_s
        while not pred():
            self.app.processEvents()
            if time.perf_counter() > t_end:
                return False
            time.sleep(0.0002)      # not a busy loop: the CPU is shared with the run being measured
        return True

    def for_s(self, s: float) -> None:
        t_end = time.perf_counter() + s
        while time.perf_counter() < t_end:
            self.app.processEvents()
            time.sleep(0.0005)


class GapMeter:
    """The largest interval between ticks of a 5 ms QTimer (an event-loop stall shows as a gap)."""

    def __init__(self):
        from qtpy.QtCore import QTimer
        self.timer = QTimer()
        self.timer.setInterval(5)
        self.timer.timeout.connect(self._tick)
        self.last = None
        self.gaps: list[float] = []

    def _tick(self):
        t = time.perf_counter()
        if self.last is not None:
            self.gaps.append((t - self.last) * 1000.0)
        self.last = t

    def start(self):
        self.last, self.gaps = None, []
        self.timer.start()

    def stop(self) -> tuple[float, int]:
        self.timer.stop()
        g = np.array(self.gaps or [0.0])
        return float(g.max()), int(np.sum(g > 100.0))


def updated(w, t0: float) -> float | None:
    """Seconds after t0 at which every imaged view painted its new render and the 3D view rendered, or None."""
    st = w.state
    ts = []
    for v in w.views:
        if st.camera_frames[v.camera_name][st.current_index] < 0:
            continue
        if not (v.last_render_t > t0 and v.last_paint_t >= v.last_render_t):
            return None
        ts.append(v.last_paint_t)
    sv = w.scene_view
    if sv is not None and sv.isVisible():
        if not sv.last_render_t > t0:
            return None
        ts.append(sv.last_render_t)
    return max(ts) - t0 if ts else 0.0


def measure_setup(app, name, trial_toml, init_dir, ligaments_csv, n_nudges: int):
    from qtpy.QtCore import QEvent, Qt
    from qtpy.QtGui import QKeyEvent

    from app.main_window import MainWindow
    pump = Pump(app)
    tmp = tempfile.mkdtemp(prefix="bench-gui-")
    w = MainWindow(enable_3d=True, interactive=False, journal_dir=Path(tmp) / "j", build_knee_model=False)
    w.resize(1366, 768)
    w.show()
    w.open_trial(trial_toml, init_dir=init_dir)
    w.set_knee_model(quick_knee_model(w, ligaments_csv))
    pump.for_s(1.5)                      # first paints, plots, 3D
    st = w.state
    base = w.renderer.base_image(w.views[0].camera_name, st.current_index)
    size = base.shape[:2]                                  # the radiograph's (the views may render smaller)
    shown = w.views[0].last_image.shape[:2]
    keys = [Qt.Key_D, Qt.Key_A, Qt.Key_O, Qt.Key_U, Qt.Key_S, Qt.Key_W]
    for v in w.views:
        v.refine_delay_ms = 250
    lat = []
    for r in range(n_nudges + 6):        # 6 warm-up nudges (numba, caches)
        ev = QKeyEvent(QEvent.KeyPress, keys[r % len(keys)], Qt.NoModifier)
        t0 = time.perf_counter()
        w.handle_key(ev)
        ok = pump.until(lambda: updated(w, t0) is not None, 10.0)
        dt = updated(w, t0) if ok else float("nan")
        if r >= 6:
            lat.append(dt * 1000.0)
        pump.for_s(0.03)
    # accurate re-render after a pause, in a worker: time until on screen, and the gap meanwhile
    gm = GapMeter()
    refine = []
    for r in range(3):
        n0 = [v.refine_count for v in w.views]
        w.handle_key(QKeyEvent(QEvent.KeyPress, keys[r % len(keys)], Qt.NoModifier))
        t0 = time.perf_counter()
        gm.start()
        pump.until(lambda: all(v.refine_count > k for v, k in zip(w.views, n0)
                               if st.camera_frames[v.camera_name][st.current_index] >= 0), 60.0)
        refine.append((time.perf_counter() - t0) * 1000.0)
        gap_refine = gm.stop()[0]
    # scrub
    scrub = []
    for r in range(2 * st.n_instants):
        key = Qt.Key_Right if (r // (st.n_instants - 1)) % 2 == 0 else Qt.Key_Left
        ev = QKeyEvent(QEvent.KeyPress, key, Qt.NoModifier)
        i0 = st.current_index
        t0 = time.perf_counter()
        w.handle_key(ev)
        if st.current_index == i0:
            continue
        ok = pump.until(lambda: updated(w, t0) is not None, 10.0)
        scrub.append(updated(w, t0) * 1000.0 if ok else float("nan"))
        pump.for_s(0.03)
    out = dict(name=name, size=size, shown=shown, views=len(w.views), nudge=lat, scrub=scrub, refine=refine,
               gap_refine=gap_refine, window=w, tmp=tmp)
    return out


def measure_tracking(app, w, n_instants: int = 4):
    pump = Pump(app)
    st = w.state
    w.reg_panel.speed.setCurrentText("normal")
    st.set_current(0)
    pump.for_s(0.5)
    # largest event-loop gap while "Track forward" runs over n_instants
    gm = GapMeter()
    done = {}
    w.runner.finished.connect(lambda c, e: done.setdefault("t", time.perf_counter()))
    t0 = time.perf_counter()
    gm.start()
    w.runner.config = w.run_config()
    w.runner.track("forward", start=0, stop=n_instants - 1)
    pump.until(lambda: "t" in done, 600.0)
    track_s = time.perf_counter() - t0
    gap, n_big = gm.stop()
    # cancel latency: Cancel 3 s into a run, until the run says it stopped
    cancels = []
    for r in range(3):
        done.clear()
        st.set_current(0)
        w.runner.track("forward", start=0, stop=st.n_instants - 1)
        pump.for_s(3.0)
        t0 = time.perf_counter()
        w.cancel_run()
        pump.until(lambda: "t" in done, 120.0)
        cancels.append((done["t"] - t0) * 1000.0)
    return dict(gap=gap, n_big=n_big, track_s=track_s, cancel=cancels)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 nudges instead of 50")
    args = ap.parse_args(argv)
    n = 20 if args.quick else 50
    from qtpy.QtWidgets import QApplication

    from small_trial import make_small_trial
    app = QApplication.instance() or QApplication([])
    tmp = tempfile.TemporaryDirectory()
    t = time.perf_counter()
    out = make_small_trial(Path(tmp.name) / "p", n_frames=6, image_size_px=512, voxel_size_mm=0.8)
    print(f"phantom made in {time.perf_counter() - t:.0f} s; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at the start")
    results = []
    r512 = measure_setup(app, "512^2 single view", out / "trial" / "trial.toml", out / "truth",
                         out / "truth" / "ligaments.csv", n)
    results.append(r512)
    real = real_biplane_trial(out / "trial", Path(tmp.name) / "real")
    if real is not None:
        rr = measure_setup(app, "1760^2 biplane (real radiographs)", real, None, out / "truth" / "ligaments.csv", n)
        rr["window"].shutdown()
        rr["window"].close()
        results.append(rr)
    else:
        print(f"(no {SAMPLE}: the 1760^2 biplane set-up is skipped)")
    for r in results:
        lat, sc = np.array(r["nudge"]), np.array(r["scrub"])
        print(f"{r['name']}: radiographs {r['size'][1]}x{r['size'][0]} (rendered at {r['shown'][1]}x"
              f"{r['shown'][0]} for the view's size), {r['views']} view(s), 3D view on")
        print(f"  nudge -> all views painted + 3D rendered: median {np.nanmedian(lat):.1f} ms, "
              f"p90 {np.nanpercentile(lat, 90):.1f} ms, max {np.nanmax(lat):.1f} ms over {len(lat)} nudges")
        print(f"  scrub step (views + 3D + plot cursor): median {np.nanmedian(sc):.1f} ms, "
              f"max {np.nanmax(sc):.1f} ms over {len(sc)} steps")
        print(f"  accurate re-render after a pause (worker thread): on screen after median "
              f"{np.median(r['refine']):.0f} ms (incl. the 250 ms pause); largest event-loop gap meanwhile "
              f"{r['gap_refine']:.0f} ms")
    tr = measure_tracking(app, r512["window"])
    print(f"Track forward, 4 instants of the 512^2 phantom ('normal' preset, {tr['track_s']:.1f} s): largest "
          f"event-loop gap {tr['gap']:.0f} ms ({tr['n_big']} gaps > 100 ms)")
    print(f"Cancel 3 s into a run -> stopped: {', '.join(f'{c:.0f}' for c in tr['cancel'])} ms "
          f"(median {np.median(tr['cancel']):.0f} ms)")
    print(f"load average at the end {os.getloadavg()[0]:.2f} (the machine is shared: figures vary with it)")
    r512["window"].shutdown()
    r512["window"].close()
    nudge = max(float(np.nanmedian(r["nudge"])) for r in results)
    scrub = max(float(np.nanmedian(r["scrub"])) for r in results)
    print(f"nudge_ms={nudge:.1f} scrub_ms={scrub:.1f} gap_ms={tr['gap']:.0f} cancel_ms={np.median(tr['cancel']):.0f}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
