"""GUI test setup.

* Qt platform: pytest-xvfb starts Xvfb and sets DISPLAY (after this file is
  imported, before collection ends); then the xcb platform is used (VTK inside
  Qt renders only there). Without a display, plain widgets run on the
  offscreen platform and the 3D view is left out (``has_display()`` False).
* ``small_trial``: a 256 px, 4-frame single-plane phantom trial, built once
  per session.
* Every test fails if it leaks a pyvista/pyvistaqt plotter.
"""
from __future__ import annotations

import os
import tempfile

import pytest

# QSettings (recent files) of the tests go to a throw-away folder, not ~/.config
os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="kneetrack-test-config-")


def has_display() -> bool:
    """True once pytest-xvfb (or a real X server) provides DISPLAY.

    pytest-xvfb sets DISPLAY in its pytest_configure, i.e. after this file is
    imported, so this is checked at fixture/collection time, not at import.
    """
    return bool(os.environ.get("DISPLAY")) and os.environ.get("QT_QPA_PLATFORM", "xcb") == "xcb"


def pytest_collection_modifyitems(config, items):
    # before any QApplication exists (it is created by the first qtbot fixture)
    if os.environ.get("DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "xcb")
    else:
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


@pytest.fixture(autouse=True)
def no_leaked_plotters():
    """Fail a test that leaves a pyvista(qt) plotter open."""
    try:
        from pyvista.plotting import plotter as pvp
    except Exception:  # pragma: no cover - pyvista missing
        yield
        return
    before = set(pvp._ALL_PLOTTERS)
    yield
    leaked = [k for k in pvp._ALL_PLOTTERS if k not in before]
    for k in leaked:  # close them so one leak does not cascade into later tests
        try:
            pvp._ALL_PLOTTERS[k].close()
        except Exception:
            pass
    assert not leaked, f"test leaked {len(leaked)} plotter(s): {leaked}"


@pytest.fixture(scope="session")
def small_trial(tmp_path_factory):
    """OUT folder with trial/trial.toml, truth/, init/ (instant 0)."""
    from small_trial import make_small_trial
    out = tmp_path_factory.mktemp("small_phantom")
    return make_small_trial(out, n_frames=4, image_size_px=256)


@pytest.fixture
def make_window(qtbot, tmp_path):
    """Factory of main windows (non-interactive; journals under tmp_path)."""
    from app.main_window import MainWindow
    made = []

    def factory(trial_out=None, *, enable_3d: bool = False, init: bool = True, build_knee_model: bool = False, **kw):
        w = MainWindow(enable_3d=enable_3d and has_display(), journal_dir=tmp_path / "journals",
                       interactive=False, build_knee_model=build_knee_model, **kw)
        qtbot.addWidget(w)
        made.append(w)
        if trial_out is not None:
            w.open_trial(trial_out / "trial" / "trial.toml", init_dir=(trial_out / "init") if init else None)
        w.show()
        qtbot.waitExposed(w)
        return w

    yield factory
    for w in made:
        w.shutdown()
        w.close()
