"""Packaged data: default configs (TOML), icons, knee template data."""
from pathlib import Path

RESOURCES_DIR = Path(__file__).resolve().parent


def resource_path(name: str) -> Path:
    """Absolute path of a packaged resource file."""
    return RESOURCES_DIR / name
