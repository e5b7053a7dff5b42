"""Key presses -> the names of ``resources/keybindings.toml``.

One application event filter maps key presses inside a window to a nudge
(``on_nudge(dof, sign, coarse)``) or an action (``on_action(name)``), so the
same path serves real keyboards and ``qtbot.keyClick``; text fields keep
their keys. Menu items show their key in the menu text but do not register a
second (QAction) shortcut.
"""
from __future__ import annotations

from collections.abc import Callable

from qtpy.QtCore import QEvent, QObject, Qt
from qtpy.QtGui import QKeySequence
from qtpy.QtWidgets import QAbstractSpinBox, QApplication, QLineEdit, QTextEdit, QWidget

__all__ = ["KeyFilter", "build_keymap", "event_key", "norm_key"]


def norm_key(s: str) -> str:
    """A key sequence text in Qt's portable form (``'Ctrl+Shift+Z'``)."""
    return QKeySequence(s).toString(QKeySequence.PortableText)


def build_keymap(kb: dict) -> dict:
    """Portable key text -> ``("nudge", dof, sign, coarse)`` or ``("action", name)``."""
    km = {}
    for name, key in kb.get("nudge", {}).items():
        dof, sign = name.split("_")
        km[norm_key(key)] = ("nudge", dof, +1 if sign == "plus" else -1, False)
        km[norm_key("Shift+" + key)] = ("nudge", dof, +1 if sign == "plus" else -1, True)
    for name, key in kb.get("actions", {}).items():
        km[norm_key(key)] = ("action", name)
    return km


def event_key(ev) -> str:
    """Portable key text of a key event ('' for a lone modifier)."""
    mods = ev.modifiers() & (Qt.ShiftModifier | Qt.ControlModifier | Qt.AltModifier | Qt.MetaModifier)
    key = ev.key()
    if key in (Qt.Key_Shift, Qt.Key_Control, Qt.Key_Alt, Qt.Key_Meta):
        return ""
    if key == Qt.Key_Backtab:
        key = Qt.Key_Tab
    try:
        seq = QKeySequence(mods.value | key if hasattr(mods, "value") else int(mods) | key)
    except TypeError:
        seq = QKeySequence(ev.keyCombination())
    return seq.toString(QKeySequence.PortableText)


class KeyFilter(QObject):
    """Application event filter dispatching the bound keys pressed inside ``window``.

    ``active()`` False (no trial open): only Ctrl+O (``on_action('open_trial')``) is handled.
    """

    def __init__(self, window: QWidget, kb: dict, *, on_nudge: Callable, on_action: Callable,
                 active: Callable[[], bool]):
        super().__init__(window)
        self.window = window
        self.keymap = build_keymap(kb)
        self._on_nudge, self._on_action, self._active = on_nudge, on_action, active

    def eventFilter(self, obj, ev):
        if ev.type() != QEvent.KeyPress or not isinstance(obj, QWidget):
            return False
        try:
            if obj.window() is not self.window:
                return False
        except RuntimeError:
            return False
        focus = QApplication.focusWidget()
        if isinstance(focus, (QLineEdit, QAbstractSpinBox, QTextEdit)) and not (ev.modifiers() & Qt.ControlModifier):
            return False
        return self.handle_key(ev)

    def handle_key(self, ev) -> bool:
        """Dispatch a key press; True if it was a binding."""
        k = event_key(ev)
        if not self._active():
            if ev.matches(QKeySequence.Open) or k == norm_key("Ctrl+O"):
                self._on_action("open_trial")
                return True
            return False
        b = self.keymap.get(k)
        if b is None:
            return False
        if b[0] == "nudge":
            self._on_nudge(b[1], b[2], coarse=b[3])
        else:
            self._on_action(b[1])
        return True
