"""Issue 19: the "clean but unhelpful" messages, re-audited: each case's one line names the file and the problem.

The cases (a folder or a symbolic link loop where a file belongs, a UTF-8 BOM, a trial without
[[bones]], C-library noise from OpenCV / FFmpeg / ITK, a camera one frame short, and others found in
the readers) are planted by ``benchmarks/audit_messages.py`` in copies of a 5-frame 64 px phantom;
kneetrack runs in this process with file descriptor 2 captured, so a library's own stderr lines
count. Every case must give exactly one stderr line holding the expected words (or, for accepted
inputs, none), and never an internal error (exit 3).
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "audit_messages.py"


def _audit():
    spec = importlib.util.spec_from_file_location("audit_messages", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_audited_case_is_one_line_naming_the_file_and_problem(tmp_path):
    audit = _audit()
    n, bad = 0, []
    for name, argv, want in audit.cases(tmp_path):
        rc, lines, out = audit.run_cli(argv)
        n += 1
        if rc == 3:
            bad.append((name, "internal error", lines))
        elif want is None:
            if lines:
                bad.append((name, "expected no message", lines))
        elif rc == 0:
            if lines or not any(all(w in x for w in want) for x in out.splitlines()):
                bad.append((name, f"expected {want} listed on stdout", lines))
        elif len(lines) != 1 or not all(w in lines[0] for w in want):
            bad.append((name, f"expected one line with {want}", lines))
    assert n >= 30
    assert not bad, "\n".join(f"{a}: {b}: {c}" for a, b, c in bad)


def test_library_noise_is_folded_into_one_line():
    from core.io.library_noise import reason
    itk = ("Exception thrown in SimpleITK ImageFileReader_Execute: /tmp/SimpleITK-build/ITK/Modules/IO/Meta/src/"
           "itkMetaImageIO.cxx:490:\nITK ERROR: MetaImageIO(0x55aec5c309b0): File cannot be read: /d/f.mha for "
           "reading.\nReason: No such file or directory")
    assert reason(itk) == "MetaImageIO: File cannot be read: /d/f.mha for reading."
    assert reason("MetaImage: M_ReadElementsData: data not read completely\n   ideal = 128 : actual = 10\n") == \
        "MetaImage: M_ReadElementsData: data not read completely; ideal = 128 : actual = 10"
    assert reason("x" * 500, limit=40) == "x" * 37 + "..."
