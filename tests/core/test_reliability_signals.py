"""Issue 19: Ctrl-C (SIGINT) or SIGTERM at any early moment of ``kneetrack`` exits 128 + signal with one line.

The ``kneetrack`` console script is started on a small phantom (``track``, default schedule, so it
runs for many seconds) and signalled 0.25-2.5 s after start: during the imports of ``app.cli`` and
of the subcommands, argument parsing, the checks before work, or the first instant. Every time the
exit status must be 130 (143 for SIGTERM), stderr exactly one line, never a traceback; OUT must hold
nothing complete (the run had not finished).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.cli import main

KNEETRACK = Path(sys.executable).parent / "kneetrack"


@pytest.fixture(scope="module")
def ph(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("relsig") / "ph"
    write_phantom(d, views="ml", n_frames=3, seed=5, image_size_px=64)
    return d


def _signalled(ph, out, delay_s, sig):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen([str(KNEETRACK), "track", str(ph / "trial"), "--init", str(ph / "init"),
                             "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env)
    time.sleep(delay_s)
    proc.send_signal(sig)
    try:
        out_b, err_b = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return proc.returncode, err_b.decode(errors="replace")


@pytest.mark.skipif(not KNEETRACK.exists(), reason="the kneetrack console script is not installed here")
@pytest.mark.parametrize("delay_s, sig", [(0.25, signal.SIGINT), (0.5, signal.SIGINT), (0.9, signal.SIGINT),
                                          (1.4, signal.SIGINT), (2.5, signal.SIGINT), (0.6, signal.SIGTERM)])
def test_early_signal_exits_with_one_line(ph, tmp_path, delay_s, sig):
    out = tmp_path / "o"
    rc, err = _signalled(ph, out, delay_s, sig)
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 128 + int(sig), (rc, err)
    assert len(lines) == 1 and "Traceback" not in err and "interrupted" in lines[0], err
    assert not (out / "run.json").exists()                  # nothing complete was written


def test_interrupt_while_parsing_in_process(monkeypatch, capsys):
    """Called in-process (no early handler), a KeyboardInterrupt during start-up is the same one line."""
    import app.cli as cli

    def boom():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", boom)
    assert main(["info", "x"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["kneetrack: interrupted during start-up (nothing written)"]
