"""The menu bar as data (commands, texts, key hints) and the Recent files submenu.

A menu item only triggers its command; whether it is enabled, and why not,
comes from :func:`app.logic.commands.command_reasons`.
"""
from __future__ import annotations

from collections.abc import Callable

from qtpy.QtCore import QSettings
from qtpy.QtGui import QAction
from qtpy.QtWidgets import QMenu, QMenuBar

__all__ = ["MENUS", "build_menus", "RecentFiles"]

#: menu -> rows: (command, text, key action), None a separator, "Recent" the recent files,
#: another str opens a submenu and "" closes it
MENUS = {
    "&File": [("open_trial", "Open trial…", "open_trial"), ("import_cfg", "Import Autoscoper .cfg…", None),
              ("assemble", "Assemble trial from files…", None),
              ("ssm_reconstruct", "Reconstruct bone from X-ray pairs (SSM)…", None), ("open_demo", "Open demo", None), "Recent",
              None, ("load_results", "Load tracking results (.tra + timeline.csv)…", None),
              ("open_session", "Open session…", None), ("save_session", "Save session", "save_session"),
              ("save_session_as", "Save session as…", None), None, "Export",
              ("export_tra", ".tra per bone…", None), ("export_kinematics", "kinematics.csv + .mot…", None),
              ("export_ligaments", "ligaments.csv…", None), ("export_png", "Overlay PNG (current instant)…", None),
              ("export_mp4", "Overlay MP4 (all instants)…", None), "", ("quit", "Quit", None)],
    "&Edit": [("undo", "Undo", "undo"), ("redo", "Redo", "redo"), None,
              ("copy_pose", "Copy pose", "copy_pose"), ("paste_pose", "Paste pose", "paste_pose"),
              ("interpolate", "Interpolate between keyframes", "interpolate"),
              ("place_bone", "Place active bone by clicking its centre…", "place_bone"), None,
              ("keyframe", "Toggle keyframe", "keyframe"),
              ("flag", "Toggle flag (suspect)", "flag"), ("next_suspect", "Next automatic suspect", "next_suspect"),
              ("previous_suspect", "Previous automatic suspect", "previous_suspect"),
              ("next_bone", "Next bone", "next_bone"), ("next_camera", "Next nudge camera", "next_camera")],
    "&Register": [("optimise_instant", "Optimise this instant", "optimise_instant"),
                  ("track_forward", "Track forward from here", "track_forward"),
                  ("track_backward", "Track backward from here", "track_backward"),
                  ("track_dialog", "Track…", "track_dialog"), ("cancel", "Cancel", "cancel")],
    "&View": [("overlay_mode", "Cycle overlay mode", "overlay_mode"), ("fit_images", "Fit images", None),
              ("frame_3d", "Frame the 3D view on the bones", None)],
    "&Help": [("show_keys", "Keys…", None), ("about", "About", None)],
}


def build_menus(bar: QMenuBar, kb: dict, trigger: Callable[[str], None]) -> tuple[dict[str, QAction], QMenu]:
    """Fill ``bar`` from :data:`MENUS`; each item calls ``trigger(command)``.

    The key of a binding is shown in the item's text only (the window's key
    filter handles the key). Returns (command -> QAction, the Recent submenu).
    """
    actions, recent = {}, None
    for title, rows in MENUS.items():
        menu = parent = bar.addMenu(title)
        menu.setToolTipsVisible(True)
        for row in rows:
            if row is None:
                parent.addSeparator()
            elif row == "":
                parent = menu
                menu.addSeparator()
            elif row == "Recent":
                recent = menu.addMenu("Recent")
            elif isinstance(row, str):
                parent = menu.addMenu(row)
                parent.setToolTipsVisible(True)
            else:
                name, text, key_action = row
                key = kb.get("actions", {}).get(key_action, "") if key_action else ""
                a = parent.addAction(text + (f"\t{key}" if key else ""))
                a.triggered.connect(lambda *_, name=name: trigger(name))
                actions[name] = a
    return actions, recent


class RecentFiles:
    """The last ten trials opened (QSettings ``recent``) shown in ``menu``; a click calls ``open_path(path)``."""

    def __init__(self, menu: QMenu, open_path: Callable[[str], None]):
        self.menu, self._open = menu, open_path
        self.add(None)

    def add(self, path: str | None) -> None:
        s = QSettings("kneetrack", "kneetrack")
        rec = s.value("recent", []) or []
        rec = [rec] if isinstance(rec, str) else list(rec)
        if path is not None:
            rec = [path] + [x for x in rec if x != path]
            s.setValue("recent", rec[:10])
        self.menu.clear()
        for p in rec[:10]:
            self.menu.addAction(p).triggered.connect(lambda *_, p=p: self._open(p))
        self.menu.setEnabled(bool(rec))
