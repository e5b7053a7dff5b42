"""The import contract: core/ in layers, core free of the GUI, the phantom out of the runtime.

The contracts live in pyproject.toml ``[tool.importlinter]``; this test runs
import-linter on them, so the suite fails when a module imports across them.
"""
from __future__ import annotations

from pathlib import Path

from importlinter import cli

REPO = Path(__file__).resolve().parents[2]


def test_import_contracts_are_kept(monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    code = cli.lint_imports(config_filename=str(REPO / "pyproject.toml"), no_cache=True)
    out = capsys.readouterr().out
    assert code == 0, out[-4000:]
    assert "broken" not in out.lower().replace("0 broken", "")
