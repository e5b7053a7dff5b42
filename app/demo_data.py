"""The built-in demo phantom: generated once into a cache folder, used by
``kneetrack demo`` and ``kneetrack gui --demo`` and by the GUI's File ▸ Open demo.

This is the one app module that imports the test-data generator
(:mod:`core.phantom`): the demo is test data by design.
"""
from __future__ import annotations

import os
from pathlib import Path

from core.phantom import PhantomResult, write_phantom

__all__ = ["generate_demo", "demo_dir", "demo_trial_path", "demo_init_dir"]


def generate_demo(out_dir, force: bool = False, progress=None, *, n_frames: int = 30,
                  image_size_px: int = 512) -> PhantomResult:
    """Write the default demo phantom (ml view, 512 px, 30 frames, seed 0) into ``out_dir``."""
    return write_phantom(Path(out_dir), views="ml", n_frames=n_frames, seed=0, image_size_px=image_size_px,
                         motion="flexion", overwrite=force, progress=progress)


def demo_dir() -> Path:
    """Cache folder of the GUI's demo (``$XDG_CACHE_HOME/kneetrack/demo``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kneetrack" / "demo"


def demo_trial_path() -> Path:
    """The cached demo phantom's ``trial.toml`` (generated on first use, seconds)."""
    out = demo_dir()
    trial = out / "trial" / "trial.toml"
    if not trial.is_file():
        generate_demo(out, True)
    return trial


def demo_init_dir() -> Path:
    """Folder of the demo's ``<bone>.tra`` initial guesses."""
    return demo_trial_path().parent.parent / "init"
