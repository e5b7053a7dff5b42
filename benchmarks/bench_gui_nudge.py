"""Nudge -> overlay redraw latency of the GUI at 512 x 512.

Opens the main window on a 512 px, 0.8 mm-voxel phantom trial (as the demo;
2 frames, written to a temporary folder), then repeats: a keyboard nudge of
the active bone (through the same key path as a real key press, including
the fsync'd journal record), the coalesced redraw it schedules (DRR of the
moved bone by splatting at half resolution, upsampled, blended over the
cached grey image, QPixmap), and a synchronous repaint of the view. Prints the median
and 90th percentile, and the accurate ray-marched re-render done after the
user stops.

    xvfb-run -a python benchmarks/bench_gui_nudge.py      # or QT_QPA_PLATFORM=offscreen
"""
from __future__ import annotations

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


def main(n: int = 60) -> int:
    from qtpy.QtCore import QEvent, QEventLoop, Qt, QTimer
    from qtpy.QtGui import QKeyEvent
    from qtpy.QtWidgets import QApplication

    from app.main_window import MainWindow

    app = QApplication.instance() or QApplication([])
    tmp = tempfile.TemporaryDirectory()
    from small_trial import make_small_trial
    out = make_small_trial(Path(tmp.name) / "p", n_frames=2, image_size_px=512, voxel_size_mm=0.8)  # as the demo
    # the knee model (built in the background after opening, ~10 s) is left out: steady-state latency
    w = MainWindow(enable_3d=False, interactive=False, journal_dir=Path(tmp.name) / "j", build_knee_model=False)
    w.open_trial(out / "trial" / "trial.toml", init_dir=out / "init")
    w.resize(1400, 900)
    w.show()
    v = w.views[0]
    loop = QEventLoop()
    v.rendered.connect(lambda m, ms: loop.quit())
    QTimer.singleShot(300, loop.quit)
    loop.exec()  # first paint
    v.refine_delay_ms = 10 ** 6  # measure the interactive path only
    img = v.last_image
    assert img.shape[:2] == (512, 512), img.shape
    keys = [Qt.Key_D, Qt.Key_A, Qt.Key_O, Qt.Key_U, Qt.Key_S, Qt.Key_W]
    # warm-up (numba, caches)
    for k in keys:
        w.handle_key(QKeyEvent(QEvent.KeyPress, k, Qt.NoModifier))
        loop.exec()
    lat, render = [], []
    for r in range(n):
        ev = QKeyEvent(QEvent.KeyPress, keys[r % len(keys)], Qt.NoModifier)
        t0 = time.perf_counter()
        w.handle_key(ev)           # nudge -> state event -> redraw scheduled
        loop.exec()                 # returns when the view has rendered the new overlay
        v.viewport().repaint()      # and painted it
        lat.append((time.perf_counter() - t0) * 1000.0)
    def uncached(method):
        v.renderer._weights.clear()  # force both bones to be re-rendered
        return v.render_now(method)

    ms_ray = [uncached("raymarch") for _ in range(5)]
    ms_splat = [uncached("splat") for _ in range(10)]
    print(f"image 512x512, {len(w.state.bone_names)} bones, DRR renderer: "
          f"{'core.render.drr' if v.renderer.has_drr else 'fallback'}; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"nudge -> overlay redrawn and painted: median {np.median(lat):.1f} ms, "
          f"p90 {np.percentile(lat, 90):.1f} ms, max {np.max(lat):.1f} ms over {n} nudges")
    print(f"(a nudge re-renders the moved bone only; the other bone's DRR is reused)")
    print(f"render of both bones from scratch (splat preview + blend): median {np.median(ms_splat):.1f} ms")
    print(f"accurate re-render of both bones after the user stops (raymarch, full res): "
          f"median {np.median(ms_ray):.1f} ms")
    w.shutdown()
    w.close()
    tmp.cleanup()
    print(f"MEDIAN_NUDGE_REDRAW_MS={np.median(lat):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
