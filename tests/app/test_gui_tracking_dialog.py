"""The tracking dialog (range, direction, passes, suspects only), the view not following the tracker,
edits during a run, and tracking results loaded as results."""
from __future__ import annotations

import numpy as np

from app.state import InstantStatus
from core.runs.config import load_run_config


def _quick(w):
    w.reg_panel.speed.setCurrentText("quick")
    assert w.run_config() == load_run_config(preset="quick")


def test_tracking_dialog_range_is_obeyed_and_the_view_stays(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    _quick(w)
    st = w.state
    st.set_current(1)

    def answer(dlg):
        assert dlg.first.value() == 1 and dlg.last.value() == st.n_instants - 1   # pre-filled: here -> last
        dlg.last.setValue(2)
        dlg.direction.setCurrentIndex(0)
        dlg.follow.setChecked(False)
        return True
    w.track_dialog_hook = answer
    edited = {}

    def edit_meanwhile(done, total, msg):   # the reviewer edits instant 2 while instant 1 is being tracked
        if not edited:
            st.set_current(2)
            st.nudge(0, +1, bone="femur")
            edited["T"] = st.pose("femur", 2)
            st.set_current(1)
    w.runner.progress.connect(edit_meanwhile)
    with qtbot.waitSignal(w.runner.finished, timeout=120000) as blocker:
        w.track_dialog()
    assert blocker.args == [False, ""]
    assert st.current_index == 1                                 # the view did not follow the tracker
    status = [int(st.status["femur"][i]) for i in range(st.n_instants)]
    assert status[1] == InstantStatus.AUTOMATIC
    assert status[0] == InstantStatus.EDITED                      # the keyframe outside the range, as it was
    assert status[3] == InstantStatus.UNTRACKED and not st.has_pose("tibia", 3)   # beyond the range: untouched
    assert st.status["tibia"][2] == InstantStatus.AUTOMATIC
    np.testing.assert_array_equal(st.pose("femur", 2), edited["T"])   # the edit made during the run was kept
    assert st.status["femur"][2] == InstantStatus.EDITED


def test_tracking_dialog_suspects_only_and_passes(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    _quick(w)
    st = w.state
    calls = []
    w.runner._start_instants = lambda instants, direction, message, all_from_pose: calls.append(
        (list(instants), direction, all_from_pose))
    from core.analysis.review import Suspect
    st.suspects = [Suspect(2, "femur", "planted")]
    w.track_dialog({"start": 0, "stop": 3, "direction": "forward", "suspects_only": True})
    assert calls[-1] == ([2], "forward", True)
    w.track_dialog({"start": 3, "stop": 1, "direction": "backward", "passes": 2})
    assert calls[-1] == ([3, 2, 1], "backward", False) and w.runner._passes_left == 1


def test_results_folder_loads_as_results_with_status_and_scores(make_window, small_trial, tmp_path):
    """A tracking output folder (<bone>.tra + timeline.csv with score_<bone>) opened as --init: the
    poses are automatic results with their scores, not keyframes, and the suspects are found again."""
    from core.io.tra import read_tra, write_tra
    from core.runs.pipeline import write_timeline_csv
    w = make_window(small_trial, init=False)
    st = w.state
    out = tmp_path / "out"
    truth = {b: read_tra(small_trial / "truth" / f"{b}.tra") for b in st.bone_names}
    scores = {b: np.array([0.81, 0.80, 0.20, 0.79][:st.n_instants]) for b in st.bone_names}  # a drop at 2
    for b in st.bone_names:
        write_tra(out / f"{b}.tra", st.trial.poses_to_tra(b, truth[b]) if st.trial else truth[b])
    write_timeline_csv(out / "timeline.csv", st.times_s, scores, {b: np.ones(st.n_instants) for b in scores},
                       overwrite=False)
    w2 = make_window(small_trial, init=False)
    w2.open_trial(small_trial / "trial" / "trial.toml", init_dir=out)
    s2 = w2.state
    assert s2.keyframes == set()
    for b in s2.bone_names:
        assert all(s2.status[b][i] == InstantStatus.AUTOMATIC for i in range(s2.n_instants))
        np.testing.assert_allclose(s2.scores[b], scores[b], atol=1e-6)
        np.testing.assert_allclose(s2.poses[b], truth[b], atol=1e-6)
    assert s2.init_dir == str(out.resolve())
    assert 2 in s2.suspect_indices()                   # the planted score drop is a suspect again ...
    items = [w2.pose_panel.suspects.item(k) for k in range(w2.pose_panel.suspects.count())]
    assert any(it.text().startswith("2: ") for it in items)     # ... listed in the Pose tab
    w2.pose_panel.suspects.itemClicked.emit(next(it for it in items if it.text().startswith("2: ")))
    assert s2.current_index == 2
    w2.timeline.bar.repaint()                          # per-bone score strips paint
    # the GUI's own export reloads with its statuses and keyframes
    s2.set_current(1)
    s2.nudge(0, +1, bone="femur")
    s2.set_keyframe(3, True)
    w2.export("tra", tmp_path / "gui_out", force=False)
    w3 = make_window(small_trial, init=False)
    w3.logic.load_results(tmp_path / "gui_out")
    s3 = w3.state
    assert s3.status["femur"][1] == InstantStatus.EDITED and s3.status["tibia"][1] == InstantStatus.AUTOMATIC
    assert s3.keyframes == {3}
    np.testing.assert_allclose(s3.scores["tibia"], scores["tibia"], atol=1e-6)
    assert np.isnan(s3.scores["femur"][1])            # a hand edit has no score
