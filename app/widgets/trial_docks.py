"""The views and panels of one open trial, docked into the main window.

Built when a trial opens and closed (views detached, the VTK plotter closed,
docks removed) before the next one replaces it. Each view and panel reads and
writes the :class:`app.state.SessionState` only.
"""
from __future__ import annotations

import traceback
from collections.abc import Callable

from qtpy.QtCore import Qt
from qtpy.QtWidgets import QDockWidget, QGridLayout, QMainWindow, QScrollArea, QWidget

from app.loading import Resources
from app.logic import joint_reason, mbmbt_reason, run_reason
from app.overlay import OverlayRenderer
from app.state import SessionState
from app.views.plots_view import PlotsView
from app.views.radiograph_view import RadiographView
from app.views.timeline_view import TimelineWidget
from app.widgets.panels import DisplayPanel, PosePanel, RegistrationPanel

__all__ = ["TrialDocks"]


class TrialDocks:
    """Radiograph views (central), timeline and plots (bottom), panels (right), 3D (left).

    ``enable_3d``: build the pyvistaqt scene (needs OpenGL); if it fails,
    ``on_message`` gets one line and the window goes on without it.
    """

    def __init__(self, window: QMainWindow, state: SessionState, res: Resources, *, enable_3d: bool,
                 on_message: Callable[[str], None]):
        self.window = window
        self._docks: list[QDockWidget] = []
        self._panels: list = []
        self.renderer = OverlayRenderer(state, res)
        central = QWidget()
        grid = QGridLayout(central)
        grid.setContentsMargins(2, 2, 2, 2)
        self.views = []
        for k, cam in enumerate(state.camera_names):
            v = RadiographView(state, self.renderer, cam)
            v.activated.connect(state.set_nudge_camera)
            grid.addWidget(v, 0, k)
            self.views.append(v)
        window.setCentralWidget(central)
        window.setCorner(Qt.BottomLeftCorner, Qt.BottomDockWidgetArea)
        window.setCorner(Qt.BottomRightCorner, Qt.BottomDockWidgetArea)
        self.timeline = TimelineWidget(state)
        tl_dock = self._dock("Timeline", self.timeline, Qt.BottomDockWidgetArea, "timeline")
        logic = getattr(window, "logic", None)
        self.pose_panel = PosePanel(state, joint_reason=joint_reason(state, res),
                                    typed_values=getattr(logic, "typed_values", None),
                                    set_typed_values=getattr(logic, "set_typed_values", None), on_error=on_message)
        d_pose = self._dock("Pose", self.pose_panel, Qt.RightDockWidgetArea, "pose", scroll=True)
        self.display_panel = DisplayPanel(state, base_image=lambda cam: self.renderer.base_image(
            cam, state.current_index))
        d_disp = self._dock("Display", self.display_panel, Qt.RightDockWidgetArea, "display", scroll=True)
        self.reg_panel = RegistrationPanel(state, run_reason=run_reason(state), mbmbt_reason=mbmbt_reason(state))
        d_reg = self._dock("Registration", self.reg_panel, Qt.RightDockWidgetArea, "registration", scroll=True)
        # tabs on the right: the window fits a 1366 x 768 screen (laptops, 1080p with a taskbar)
        window.tabifyDockWidget(d_pose, d_disp)
        window.tabifyDockWidget(d_disp, d_reg)
        d_pose.raise_()
        self.scene_view = None
        if enable_3d:
            try:
                from app.views.scene_view import (
                    SceneView,  # deferred: VTK is heavy and needs OpenGL
                )
                self.scene_view = SceneView(state, res)
                self._dock("3D", self.scene_view, Qt.LeftDockWidgetArea, "scene3d")
                window.resizeDocks([self._docks[-1]], [300], Qt.Horizontal)
            except Exception as exc:  # noqa: BLE001 - 3D is optional (no OpenGL)
                traceback.print_exc()
                on_message(f"3D view unavailable: {type(exc).__name__}: {exc}")
                self.scene_view = None
        self.plots = PlotsView(state, res)
        pd = self._dock("Kinematics and ligaments", self.plots, Qt.BottomDockWidgetArea, "plots")
        window.splitDockWidget(pd, tl_dock, Qt.Vertical)

    def _dock(self, title: str, w: QWidget, area, name: str, *, scroll: bool = False) -> QDockWidget:
        d = QDockWidget(title, self.window)
        d.setObjectName(name)
        if scroll:                 # a tall panel scrolls instead of forcing the window's minimum height
            sa = QScrollArea()
            sa.setWidgetResizable(True)
            sa.setFrameShape(QScrollArea.NoFrame)
            sa.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
            sa.setWidget(w)
            sa.setMinimumWidth(w.sizeHint().width() + 16)
            d.setWidget(sa)
        else:
            d.setWidget(w)
        self.window.addDockWidget(area, d)
        self._docks.append(d)
        self._panels.append(w)
        return d

    def knee_model_ready(self) -> None:
        """Redraw what shows the knee model (ligament plot, 3D strain colours)."""
        for view in (self.plots, self.scene_view):
            if view is not None:
                view.set_knee_model_ready()

    def close(self) -> None:
        """Detach every view from the state, close the 3D plotter, remove the docks (idempotent)."""
        for p in self._panels:
            if hasattr(p, "detach"):
                p.detach()
        self._panels.clear()
        for v in self.views:
            v.detach()
        self.views.clear()
        if self.scene_view is not None:
            self.scene_view.close_plotter()
            self.scene_view = None
        for d in self._docks:
            self.window.removeDockWidget(d)
            d.deleteLater()
        self._docks.clear()
