"""Qt-free GUI logic: the workspace (session, commands, exports, runs), command rules, key table."""
from app.logic.commands import (
           command_reasons,
           joint_reason,
           kinematics_reason,
           mbmbt_reason,
           run_reason,
)
from app.logic.keys import (
           JOINT_DOFS,
           NUDGE_DOFS,
           keybindings_markdown,
           load_keybindings,
)
from app.logic.workspace import EXPORT_FILES, Workspace

__all__ = ["Workspace", "EXPORT_FILES", "command_reasons", "joint_reason", "kinematics_reason", "mbmbt_reason",
           "run_reason", "JOINT_DOFS", "NUDGE_DOFS", "keybindings_markdown", "load_keybindings"]
