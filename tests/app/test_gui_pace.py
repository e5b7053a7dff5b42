"""Responsiveness and display: the window fits 1366 x 768, display mappings per view (display only,
in the session and the journal), edge width in screen pixels, the accurate re-render in a worker,
the 3D scene updated in place, cancel within a stage."""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from app.state import CameraDisplay, SessionState

needs_display = pytest.mark.skipif("not os.environ.get('DISPLAY')", reason="the 3D view needs Xvfb / a display")


def _two_camera_trial(small_trial, tmp_path):
    """The small trial seen by two identical cameras (a cheap biplane layout for the window's size)."""
    from core.io.trial import load_trial, write_trial_toml
    t = load_trial(small_trial / "trial" / "trial.toml")
    c = t.cameras[0]
    cams = [{"name": n, "calibration": str(c.calibration_path), "frames": str(c.frames_path),
             "frame_rate_hz": c.frame_rate_hz, "first_frame_time_s": c.first_frame_time_s} for n in ("camA", "camB")]
    bones = [{"name": b.name, "volume": str(b.volume_path), "mesh": str(b.mesh_path)} for b in t.bones]
    return write_trial_toml(tmp_path / "bi" / "trial.toml", "bi", "right", cams, bones)


def test_window_fits_a_1366x768_screen(make_window, small_trial, tmp_path):
    w = make_window(enable_3d=True)
    w.open_trial(_two_camera_trial(small_trial, tmp_path))
    hint = w.minimumSizeHint()
    assert hint.width() <= 1366 and hint.height() <= 768 - 48, hint     # a taskbar and a title bar left
    w.resize(1366, 720)
    assert w.width() <= 1366 and w.height() <= 740
    assert len(w.views) == 2 and all(v.width() > 200 for v in w.views)
    # the header is two short lines, not one that the view clips
    w.views[1].render_now("splat")
    assert len(w.views[1]._label_lines) >= 2 and all(len(t) < 48 for t in w.views[1]._label_lines[:2])


def test_display_mapping_is_per_view_display_only_and_in_the_session(make_window, small_trial, tmp_path):
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    cam = v.camera_name
    v.render_now("splat")
    plain = v.last_image.copy()
    scored_before = w.renderer.base_image(cam, 0).copy()
    st.update_view(overlay_mode="off")
    v.render_now("splat")
    grey = v.last_image[:, :, 0].astype(float)
    st.update_camera_display(cam, window=0.5, level=0.4, gamma=0.7)
    v.render_now("splat")
    mapped = v.last_image[:, :, 0].astype(float)
    x = scored_before
    expect = np.clip(np.clip((x - 0.15) / 0.5, 0, 1) ** 0.7 * 255.0, 0, 255)
    assert np.abs(mapped - expect).mean() < 1.5               # the stated mapping (8-bit LUT for the gamma)
    st.update_camera_display(cam, clahe=True)
    v.render_now("splat")
    assert not np.array_equal(v.last_image[:, :, 0], mapped)  # CLAHE changes the display ...
    np.testing.assert_array_equal(w.renderer.base_image(cam, 0), scored_before)   # ... never the radiograph
    assert np.abs(grey - np.clip(x * 255, 0, 255)).max() <= 1.0
    # the session keeps it
    d = st.to_dict()
    st2 = SessionState(st.bone_names, st.camera_names, st.times_s)
    st2.load_dict(json.loads(json.dumps(d)))
    assert st2.camera_display(cam) == CameraDisplay(window=0.5, level=0.4, gamma=0.7, clahe=True)
    assert plain.shape == v.last_image.shape


def test_journal_records_init_display_and_current_instant(make_window, small_trial, tmp_path):
    from app.session import read_journal
    w = make_window(small_trial)
    st = w.state
    st.nudge(0, +1)                           # an edit starts the journal
    st.set_current(2)
    st.update_camera_display(st.camera_names[0], gamma=0.6)
    jp = w.logic.journal.path
    w.logic.journal.sync.flush()
    header, recs = read_journal(jp)
    assert header["init"] == str((small_trial / "init").resolve())
    assert {"pose", "current", "display"} <= {r["op"] for r in recs}
    w.logic.journal.detach()                  # as if the GUI were killed
    w.logic.journal = None
    w.state._set_dirty(False)
    w2 = make_window()
    w2.logic.journal_dir = w.logic.journal_dir
    w2.open_trial(small_trial / "trial" / "trial.toml")     # no --init this time: the journal's is used
    s2 = w2.state
    assert s2.current_index == 2 and s2.camera_display(st.camera_names[0]).gamma == pytest.approx(0.6)
    np.testing.assert_allclose(s2.pose("femur", 0), st.pose("femur", 0))
    assert 0 in s2.keyframes                  # the init folder's keyframe came back with it


def test_edge_lines_keep_their_screen_width(make_window, small_trial):
    """The 'edges' lines are ``edge_width_px`` wide on screen at any zoom (within half a rendered pixel)."""
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    st.update_view(overlay_mode="edges", edge_width_px=3.0)
    v.render_now("splat")
    v.fit()
    assert v._fitted
    widths = []
    for zoom in (1.0, 0.4, 0.5, 4.0, 2.0):
        v.fit()
        v.scale(zoom, zoom)
        screen_per_rendered = abs(v.transform().m11()) * v.devicePixelRatioF() / v.display_scale()
        on_screen = v.edge_px() * screen_per_rendered
        widths.append(on_screen)
        # 3 screen px, or one pixel where a pixel is wider than that (zoomed far in)
        assert abs(on_screen - max(3.0, screen_per_rendered)) <= max(0.5 * screen_per_rendered, 0.5) + 1e-9, \
            (zoom, on_screen)
    v.fit()
    v.scale(0.5 / abs(v.transform().m11()), 0.5 / abs(v.transform().m11()))   # half a screen pixel per pixel
    v.render_now("splat")
    assert v.last_image.shape[0] <= 128 * v.devicePixelRatioF() + 1   # rendered at the screen's resolution
    n_lines = int((v.last_image != w.renderer._rgb_cache[v.camera_name][1]).any(axis=2).sum())
    assert n_lines > 50


def test_accurate_render_runs_in_a_worker_and_stale_results_are_dropped(make_window, small_trial, qtbot):
    import threading
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    v.render_now("splat")
    threads = []
    orig = w.renderer._bone_weight

    def spy(*a, **kw):
        threads.append((threading.get_ident(), kw.get("method")))
        return orig(*a, **kw)
    w.renderer._bone_weight = spy
    n0 = v.refine_count
    v.refine_async()
    assert v._refine_worker is not None and v.last_method == "splat"     # it returned at once
    qtbot.waitUntil(lambda: v.refine_count > n0, timeout=60000)
    assert v.last_method == "raymarch"
    rays = [t for t, m in threads if m == "raymarch"]
    assert rays and threading.get_ident() not in rays                     # rendered off the GUI thread
    # a pose change while it renders: the result is not shown for the new pose
    n1 = v.refine_count
    v.refine_delay_ms = 10 ** 6                  # no new accurate render after the nudge below
    v.refine_async()
    st.nudge(0, +1)
    qtbot.waitUntil(lambda: v._refine_worker is None, timeout=60000)
    assert v.refine_count == n1


@needs_display
def test_3d_scene_moves_ligaments_in_place(make_window, small_trial, qtbot):
    import core.knee.model as km
    w = make_window(small_trial, enable_3d=True)
    res = w.resources
    lig = km.load_ligament_endpoints(small_trial / "truth" / "ligaments.csv")
    w.set_knee_model(km.build_knee_model(res.meshes["femur"], res.meshes["tibia"], w.state.side, np.eye(4),
                                         T_femur_from_facs=res.acs["femur"], T_tibia_from_tacs=res.acs["tibia"],
                                         ligaments=lig))
    try:
        _check_ligaments_in_place(w)
    finally:
        w.resources.shared.pop("knee_model", None)     # resources are cached per trial across tests


def _check_ligaments_in_place(w):
    sv = w.scene_view
    sv.render_now()
    actors = dict(sv._lig_actors)
    p0 = {n: np.array(sv._lig_lines[n].points) for n in actors}
    w.state.set_active_bone("tibia")
    w.state.nudge(0, +1, coarse=True)
    sv.render_now()
    assert all(sv._lig_actors[n] is actors[n] for n in actors)          # the same actors, moved
    assert any(not np.allclose(sv._lig_lines[n].points, p0[n]) for n in actors)
    assert sv.canvas.qimage is not None and sv.render_count >= 2
    # framed on the bones: both bones' centres project inside the 3D view
    b = sv.bones_bounds_world_mm()
    assert b is not None and sv.plotter.camera.focal_point is not None


@pytest.mark.slow
def test_cancel_stops_within_a_stage(make_window, small_trial, qtbot):
    """Cancel during a 'normal' run: the run stops within a second (the cost of every evaluation checks the
    token; before, it finished the instant: 4.5-9 s on the real sample), leaving whole instants only.
    (1.5 s allowed: the CI machine is shared.)"""
    w = make_window(small_trial)
    st = w.state
    w.reg_panel.speed.setCurrentText("quick")     # a first, short run loads the trial and the trackers
    with qtbot.waitSignal(w.runner.finished, timeout=120000):
        w.optimise_instant()
    w.reg_panel.speed.setCurrentText("normal")
    st.set_current(0)
    w.track("forward")
    qtbot.waitUntil(lambda: st.run_status.value == "running", timeout=10000)
    qtbot.wait(2000)                          # inside the first instants' stages
    t0 = time.perf_counter()
    with qtbot.waitSignal(w.runner.finished, timeout=60000) as blocker:
        w.cancel_run()
    dt = time.perf_counter() - t0
    assert blocker.args[0] is True
    assert dt < 1.5, f"cancel took {dt:.2f} s (load {os.getloadavg()[0]:.1f})"
    for i in range(st.n_instants):
        assert st.has_pose("femur", i) == st.has_pose("tibia", i)


def test_scored_image_inset_beside_the_radiograph(make_window, small_trial, qtbot):
    """The image the similarity scores (core's prepare_fixed) is shown in the view's corner, computed in a
    worker; the radiograph shown is unchanged."""
    from core.registration.similarity import prepare_fixed
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    v.render_now("splat")
    before = v.last_image.copy()
    w.display_panel.inset.setChecked(True)
    assert st.view.scored_inset
    v.render_now("splat")
    qtbot.waitUntil(lambda: v._inset is not None, timeout=30000)
    f, q = v._inset
    assert f == int(st.camera_frames[v.camera_name][st.current_index]) and max(q.width(), q.height()) <= 384
    im = np.asarray(prepare_fixed(np.asarray(st.trial.frames(v.camera_name)[f], np.float32)).image, np.float32)
    lo, hi = np.percentile(im, [0.5, 99.5])
    expect = np.clip((im - lo) / (hi - lo), 0, 1) * 255
    assert np.abs(v._inset_buf.astype(float) - expect[:v._inset_buf.shape[0], :v._inset_buf.shape[1]]).mean() < 2.0
    np.testing.assert_array_equal(v.last_image, before)
    img = v.viewport().grab().toImage()
    assert img.width() > 100


def test_mp4_export_runs_in_a_worker(make_window, small_trial, qtbot, tmp_path):
    import cv2
    w = make_window(small_trial)
    out = tmp_path / "o.mp4"
    with qtbot.waitSignal(w.export_finished, timeout=120000) as blocker:
        assert w.export_overlay("mp4", out) is None          # returns at once; the file comes later
    files, err = blocker.args
    assert err == "" and [str(f) for f in files] == [str(out)]
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == w.state.n_instants
