"""The GUI's commands and when each one can run (Qt-free).

:func:`command_reasons` maps every command name to ``None`` (enabled) or the
one-line reason it is disabled; the window shows the reason as the menu
item's tooltip. Reasons are preconditions of the trial or of the session
(no trial open, a run in progress, no femur and tibia), never missing code.
"""
from __future__ import annotations

from app.loading import Resources, knee_model_reason
from app.state import RunStatus, SessionState

__all__ = ["ALWAYS", "NEEDS_TRIAL", "RUN_COMMANDS", "command_reasons", "run_reason", "mbmbt_reason",
           "joint_reason", "kinematics_reason"]

#: commands available with or without a trial
ALWAYS = ("open_trial", "import_cfg", "assemble", "ssm_reconstruct", "open_demo", "open_session", "quit", "show_keys", "about")
#: commands that need an open trial
NEEDS_TRIAL = ("save_session", "save_session_as", "export_tra", "export_kinematics", "export_ligaments",
               "export_png", "export_mp4", "undo", "redo", "keyframe", "flag", "next_suspect",
               "previous_suspect", "next_bone", "next_camera", "overlay_mode", "fit_images",
               "optimise_instant", "track_forward", "track_backward", "cancel", "copy_pose", "paste_pose",
               "interpolate", "place_bone", "track_dialog", "load_results", "frame_3d")
#: commands that start a registration
RUN_COMMANDS = ("optimise_instant", "track_forward", "track_backward", "track_dialog")

_NO_TRIAL = "open a trial first"
_BUSY = "a registration is running (Cancel stops it)"


def run_reason(state: SessionState) -> str | None:
    """Why no registration can run on this trial (None: it can)."""
    if not state.bone_names:
        return "the trial has no bones to register"
    return None


def mbmbt_reason(state: SessionState | None) -> str | None:
    """Why MbMBT cannot run on this trial (None: it can)."""
    if state is not None and (len(state.camera_names) != 1 or not {"femur", "tibia"} <= set(state.bone_names)):
        return "MbMBT needs a single-plane trial with a femur and a tibia"
    return None


def joint_reason(state: SessionState, res: Resources | None) -> str | None:
    """Why the tibia cannot be nudged in joint (Grood–Suntay) coordinates (None: it can)."""
    if not {"femur", "tibia"} <= set(state.bone_names):
        return "joint coordinates need a femur and a tibia in the trial"
    if res is not None and not {"femur", "tibia"} <= set(res.acs):
        return "femur/tibia anatomical frames could not be computed for this trial"
    return None


def kinematics_reason(state: SessionState) -> str | None:
    """Why kinematics.csv cannot be exported (None: it can)."""
    if not {"femur", "tibia"} <= set(state.bone_names):
        return "kinematics need a femur and a tibia in the trial"
    return None


def command_reasons(state: SessionState | None, res: Resources | None = None) -> dict[str, str | None]:
    """Command name -> None when it can run now, else the one-line reason it cannot."""
    out: dict[str, str | None] = {c: None for c in ALWAYS}
    if state is None:
        out.update({c: _NO_TRIAL for c in NEEDS_TRIAL})
        return out
    out.update({c: None for c in NEEDS_TRIAL})
    running = state.run_status != RunStatus.IDLE
    out["undo"] = _BUSY if running else (None if state.can_undo else "nothing to undo")
    out["redo"] = _BUSY if running else (None if state.can_redo else "nothing to redo")
    for c in RUN_COMMANDS:
        out[c] = run_reason(state) or (_BUSY if running else None)
    out["cancel"] = None if state.run_status == RunStatus.RUNNING else "no registration is running"
    out["export_kinematics"] = kinematics_reason(state)
    out["export_ligaments"] = kinematics_reason(state) or (
        knee_model_reason(state, res) if res is not None else None)
    return out
