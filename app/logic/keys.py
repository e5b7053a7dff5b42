"""Key bindings (``resources/keybindings.toml``) as data: the table, the nudge
degrees of freedom they drive and the Help ▸ Keys text. Qt-free; the window
maps key events onto these names."""
from __future__ import annotations

import tomllib
from importlib import resources as ir
from pathlib import Path

__all__ = ["NUDGE_DOFS", "JOINT_DOFS", "DEFAULT_ACTIONS", "load_keybindings", "keybindings_markdown", "default_steps"]

#: nudge key -> SessionState.nudge dof (camera axes: translation x, y, z, rotation x, y, z)
NUDGE_DOFS = {"tx": 0, "ty": 1, "tz": 2, "rx": 3, "ry": 4, "rz": 5}
#: joint-mode mapping of the six nudge keys -> (JointCoordinates index, sign)
#: JC order: flexion_deg, adduction_deg, internal_rotation_deg, anterior_mm, proximal_mm, medial_mm
JOINT_DOFS = {"tx": (5, +1), "ty": (4, -1), "tz": (3, +1), "rx": (0, +1), "ry": (1, +1), "rz": (2, +1)}


#: actions bound by default where the table does not bind them (a table entry wins)
DEFAULT_ACTIONS = {"copy_pose": "Ctrl+C", "paste_pose": "Ctrl+V", "interpolate": "Ctrl+I",
                   "place_bone": "P", "track_dialog": "Ctrl+T"}


def load_keybindings(path=None) -> dict:
    """The key binding table (``resources/keybindings.toml`` unless ``path``), with
    :data:`DEFAULT_ACTIONS` for the actions it leaves out."""
    if path is None:
        text = ir.files("resources").joinpath("keybindings.toml").read_text(encoding="utf-8")
    else:
        text = Path(path).read_text(encoding="utf-8")
    kb = tomllib.loads(text)
    actions = kb.setdefault("actions", {})
    used = set(actions.values())
    for name, key in DEFAULT_ACTIONS.items():
        if name not in actions and key not in used:
            actions[name] = key
    return kb


def default_steps(kb: dict) -> dict[str, float]:
    """The table's nudge step sizes (``translation_mm``, ``rotation_deg``, ``coarse_factor``)."""
    steps = kb.get("steps", {})
    return {k: float(steps[k]) for k in ("translation_mm", "rotation_deg", "coarse_factor") if k in steps}


def keybindings_markdown(kb: dict | None = None) -> str:
    """Markdown table of the bindings (Help ▸ Keys and the README)."""
    kb = kb or load_keybindings()
    cam = {"tx": "translate along camera x (image right)", "ty": "translate along camera y (image down)",
           "tz": "translate along camera z (away from the source)", "rx": "rotate about camera x",
           "ry": "rotate about camera y", "rz": "rotate about camera z (in-plane)"}
    jc_names = ["flexion", "adduction", "internal rotation", "anterior", "proximal", "medial"]
    rows = ["| Keys (− / +) | Camera frame (active bone) | Joint mode G (tibia, Grood–Suntay) |", "|---|---|---|"]
    nd = kb.get("nudge", {})
    for d, text in cam.items():
        k, sgn = JOINT_DOFS[d]
        minus, plus = nd.get(d + "_minus", "?"), nd.get(d + "_plus", "?")
        up, down = (plus, minus) if sgn > 0 else (minus, plus)
        rows.append(f"| {minus} / {plus} | {text} | {jc_names[k]} + with {up}, − with {down} |")
    rows.append("| Shift + nudge key | coarse step (× coarse_factor) | same |")
    rows += ["", "| Key | Action |", "|---|---|"]
    for a, k in kb.get("actions", {}).items():
        rows.append(f"| {k} | {a.replace('_', ' ')} |")
    for a, k in kb.get("mouse", {}).items():
        rows.append(f"| mouse | {k} |")
    s = kb.get("steps", {})
    rows.append(f"\nDefault steps: {s.get('translation_mm')} mm, {s.get('rotation_deg')} deg, "
                f"coarse factor {s.get('coarse_factor')}.")
    return "\n".join(rows)
