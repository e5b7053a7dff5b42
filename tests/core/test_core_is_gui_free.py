"""core/ must never import the GUI layer (Qt, VTK, pyvista) or app/."""
import ast
from pathlib import Path

FORBIDDEN = {"qtpy", "PySide6", "PyQt5", "PyQt6", "vtk", "vtkmodules", "pyvista", "pyvistaqt", "app"}


def test_core_imports_no_gui():
    core = Path(__file__).resolve().parents[2] / "core"
    offenders = []
    for py in core.rglob("*.py"):
        tree = ast.parse(py.read_text(encoding="utf-8"), filename=str(py))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                if n.split(".")[0] in FORBIDDEN:
                    offenders.append(f"{py.relative_to(core.parent)}: {n}")
    assert offenders == [], offenders
    assert len(list(core.rglob("*.py"))) > 3  # the scan really saw the package
