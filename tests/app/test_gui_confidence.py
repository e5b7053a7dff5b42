"""Confidence in the GUI: flagged instants marked on the timeline, figures in its tooltip, suspects fed."""
from __future__ import annotations

import numpy as np

from app.state import InstantStatus
from app.views.timeline_view import LOW_CONFIDENCE_COLOUR
from core.analysis.confidence import InstantConfidence


def _violet_columns(bar) -> set[int]:
    img = bar.grab().toImage()
    c0 = LOW_CONFIDENCE_COLOUR
    return {x for x in range(img.width()) for y in range(img.height())
            if (lambda c: abs(c.red() - c0.red()) < 8 and abs(c.green() - c0.green()) < 8
                and abs(c.blue() - c0.blue()) < 8)(img.pixelColor(x, y))}


def test_low_confidence_is_marked_explained_and_suspected(make_window, small_trial, qtbot):
    from core.io.tra import read_tra
    w = make_window(small_trial)
    st = w.state
    for b in st.bone_names:
        T = read_tra(small_trial / "truth" / f"{b}.tra")
        for i in range(st.n_instants):
            st.set_pose(b, i, T[i], status=InstantStatus.AUTOMATIC, score=0.8, undoable=False)
    ok = InstantConfidence(score=0.8, sigma_ray_mm=0.4, sigma_rot_deg=np.full(3, 0.3), sigma_long_deg=0.4)
    amb = InstantConfidence(score=0.8, sigma_ray_mm=0.4, sigma_rot_deg=np.full(3, 0.3), sigma_long_deg=0.4,
                            alt_offset_mm=17.0, alt_gap=0.002, alt_view="cam1", ambiguous=True)
    for i in range(st.n_instants):
        st.set_confidence(i, {"femur": amb if i == 2 else ok, "tibia": ok})
    assert list(np.flatnonzero(st.confidence_flags())) == [2]
    qtbot.waitUntil(lambda: st.suspect_indices() == [2], timeout=3000)       # fed into the suspects
    assert any("ambiguous" in r for r in st.suspect_reasons(2))
    # the bar marks instant 2's cell only (4 instants: the third quarter of the strip)
    bar = w.timeline.bar
    cols = _violet_columns(bar)
    assert cols and all(bar.index_at(x) == 2 for x in cols)
    st.set_current(2)
    assert "low confidence" in w.timeline.info.text()
    tip = w.timeline.info_tooltip(with_polarity=True)
    assert "femur: +/-0.4 mm along the ray" in tip and "ambiguous: another pose 17 mm away" in tip
    assert "radiograph polarity" in tip and "cam1: dark_bone" in tip
    # a hand edit makes the figures stale: the mark goes
    st.set_pose("femur", 2, st.poses["femur"][2], status=InstantStatus.EDITED)
    assert not st.confidence_flags().any()
    qtbot.waitUntil(lambda: not _violet_columns(bar), timeout=3000)
