"""Issue 19: produce each "clean but unhelpful" input case and print what kneetrack says.

Usage: ``python benchmarks/audit_messages.py [--tmp DIR]``

Each case plants one defect in a copy of a small phantom trial (5 frames, 64 px; biplane where
the case needs two cameras), runs ``kneetrack`` in this process (``app.cli.main``) with stderr
captured at the file-descriptor level (so C-library noise from OpenCV / FFmpeg / ITK shows too),
and prints: case, exit status, the number of stderr lines, and the last line. A good message is
one line naming the file and the actual problem. ``tests/core/test_reliability_messages.py``
asserts the same cases.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@contextlib.contextmanager
def capture_fd2():
    """Capture everything written to file descriptor 2 (Python and C libraries alike)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        box = []
        try:
            yield box
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            box.append(tmp.read().decode(errors="replace"))


def run_cli(argv) -> tuple[int, list[str], str]:
    """(exit status, non-empty stderr lines, stdout) of ``kneetrack ARGV`` run in this process."""
    import io
    from app.cli import main
    out, err = io.StringIO(), io.StringIO()      # (sys.stderr too: under pytest it is not descriptor 2)
    with capture_fd2() as box, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:     # argparse
            rc = int(exc.code or 0)
    text = box[0] + err.getvalue()
    return rc, [x for x in text.splitlines() if x.strip()], out.getvalue()


def _copy(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    return dst


def cases(root: Path):
    """Yield (name, argv, must-appear-in-the-message) for each planted defect."""
    from core.phantom import write_phantom
    ml, bi = root / "ml", root / "bi"
    if not ml.exists():
        write_phantom(ml, views="ml", n_frames=5, seed=4, image_size_px=64)
    if not bi.exists():
        write_phantom(bi, views="biplane", n_frames=5, seed=4, image_size_px=64)
    k = [0]

    def case_dir(src=ml):
        k[0] += 1
        return _copy(src, root / f"case{k[0]:02d}")

    def track(d, *extra):
        return ["track", d / "trial", "--init", d / "init", "--out", d / "out", "--quiet", *extra]

    # a folder where a file belongs
    d = case_dir()
    (d / "trial/calibration/cam1.txt").unlink()
    (d / "trial/calibration/cam1.txt").mkdir()
    yield "calibration is a folder", ["info", d / "trial"], ["cam1.txt", "is a folder"]
    d = case_dir()
    (d / "init/femur.tra").unlink()
    (d / "init/femur.tra").mkdir()
    yield "init .tra is a folder", track(d), ["femur.tra", "is a folder"]
    d = case_dir()
    (d / "trial/models/femur.stl").unlink()
    (d / "trial/models/femur.stl").mkdir()
    yield "mesh is a folder", ["info", d / "trial"], ["femur.stl", "is a folder"]
    d = case_dir()
    (d / "trial/volumes/femur.nii.gz").unlink()
    (d / "trial/volumes/femur.nii.gz").mkdir()
    # (a folder is how a DICOM series is given: the message says it holds none)
    yield "volume is a folder", ["info", d / "trial"], ["femur.nii.gz", "no DICOM series in this folder"]
    d = case_dir()
    (d / "cfg.toml").mkdir()
    yield "config is a folder", track(d, "--config", d / "cfg.toml"), ["cfg.toml", "is a folder"]
    # a symbolic link loop where a file belongs
    for what, rel, argv in (("trial.toml", "trial/trial.toml", lambda d: ["info", d / "trial/trial.toml"]),
                            ("calibration", "trial/calibration/cam1.txt", lambda d: ["info", d / "trial"]),
                            ("volume", "trial/volumes/femur.nii.gz", lambda d: ["info", d / "trial"]),
                            ("mesh", "trial/models/femur.stl", lambda d: ["info", d / "trial"]),
                            ("init .tra", "init/femur.tra", lambda d: track(d))):
        d = case_dir()
        p = d / rel
        p.unlink()
        os.symlink(p.name, p)
        yield f"{what} is a symlink loop", argv(d), [p.name, "symbolic link loop"]
    d = case_dir()
    os.symlink("cfg.toml", d / "cfg.toml")
    yield "config is a symlink loop", track(d, "--config", d / "cfg.toml"), ["cfg.toml", "symbolic link loop"]
    d = case_dir()
    os.symlink("nowhere.toml", d / "cfg.toml")
    yield "config is a broken link", track(d, "--config", d / "cfg.toml"), ["cfg.toml", "broken symbolic link"]
    # a UTF-8 byte-order mark (accepted everywhere: the run goes on to its next check)
    d = case_dir()
    t = d / "trial/trial.toml"
    t.write_bytes(b"\xef\xbb\xbf" + t.read_bytes())
    yield "UTF-8 BOM in trial.toml (accepted)", ["info", d / "trial"], None
    d = case_dir()
    t = d / "trial/calibration/cam1.txt"
    t.write_bytes(b"\xef\xbb\xbf" + t.read_bytes())
    yield "UTF-8 BOM in a calibration (accepted)", ["info", d / "trial"], None
    d = case_dir()
    t = d / "init/femur.tra"
    t.write_bytes(b"\xef\xbb\xbf" + t.read_bytes())
    yield "UTF-8 BOM in an init .tra (accepted)", ["kinematics", "--help"], None
    # a trial without [[bones]]
    d = case_dir()
    t = d / "trial/trial.toml"
    t.write_text(t.read_text().split("[[bones]]")[0])
    # (a camera-only trial is valid for info, which says "bones: 0"; track refuses it)
    yield "trial without [[bones]]: info", ["info", d / "trial"], ["bones: 0"]
    yield "trial without [[bones]]: track", track(d), ["trial.toml", "no [[bones]]"]
    # library noise: corrupt PNG, corrupt video, corrupt volumes (ITK / nibabel)
    d = case_dir()
    (d / "trial/radiographs/cam1/frame_0002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    yield "corrupt PNG frame (OpenCV)", track(d), ["frame_0002.png", "not a valid PNG"]
    d = case_dir()
    good = (d / "trial/radiographs/cam1/frame_0001.png").read_bytes()
    (d / "trial/radiographs/cam1/frame_0002.png").write_bytes(good[:len(good) // 2])
    yield "truncated PNG frame (libpng)", track(d), ["frame_0002.png", "unreadable image"]
    d = case_dir()
    shutil.rmtree(d / "trial/radiographs/cam1")
    (d / "trial/radiographs/cam1.avi").write_bytes(b"RIFF\x00\x00\x00\x00AVI LIST" + os.urandom(2000))
    t = d / "trial/trial.toml"
    t.write_text(t.read_text().replace('frames = "radiographs/cam1"', 'frames = "radiographs/cam1.avi"'))
    yield "corrupt video (FFmpeg)", ["info", d / "trial"], ["cam1.avi", "video"]
    d = case_dir()
    (d / "trial/volumes/femur.nii.gz").write_bytes(b"\x1f\x8b" + os.urandom(500))
    yield "corrupt NIfTI (nibabel/gzip)", ["info", d / "trial"], ["femur.nii.gz"]
    d = case_dir()
    (d / "trial/volumes/femur.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\n"
                                                b"ElementType = MET_SHORT\nElementDataFile = LOCAL\n" + b"\0" * 10)
    t = d / "trial/trial.toml"
    t.write_text(t.read_text().replace("volumes/femur.nii.gz", "volumes/femur.mha"))
    yield "truncated MetaImage (ITK)", ["info", d / "trial"], ["femur.mha"]
    d = case_dir()
    (d / "trial/models/femur.stl").write_bytes(b"solid x\nfacet normal 0 0 1\n outer loop\n vertex 1 2\n")
    yield "corrupt STL (trimesh)", ["info", d / "trial"], ["femur.stl"]
    # a camera one frame short (biplane)
    d = case_dir(bi)
    frames = sorted((d / "trial/radiographs/cam2").iterdir())
    frames[-1].unlink()
    yield "camera one frame short: track", track(d), ["cam1 5", "cam2 4"]
    # others found in the readers
    d = case_dir()
    (d / "init/femur.tra").write_bytes(b"\xff\xfe" + b"1,0\n")
    yield "init .tra not UTF-8", track(d), ["femur.tra", "UTF-8"]
    d = case_dir()
    (d / "init/femur.tra").write_text("")
    yield "init .tra empty", track(d), ["femur.tra"]
    d = case_dir()
    (d / "trial/calibration/cam1.txt").write_text("")
    yield "calibration empty", ["info", d / "trial"], ["cam1.txt"]
    d = case_dir()
    (d / "trial/calibration/cam1.txt").write_bytes(b"\x00\x01\x02binary")
    yield "calibration binary", ["info", d / "trial"], ["cam1.txt"]
    d = case_dir()
    t = d / "trial/trial.toml"
    t.write_bytes(b"\xff\xfe" + t.read_bytes())
    yield "trial.toml not UTF-8", ["info", d / "trial"], ["trial.toml", "UTF-8"]
    d = case_dir()
    (d / "init").rename(d / "init_gone")
    yield "init folder missing", track(d), ["init", "not found"]
    d = case_dir()
    (d / "trial/radiographs/cam1").rename(d / "trial/radiographs/gone")
    yield "frames folder missing", ["info", d / "trial"], ["cam1", "not found"]
    d = case_dir()
    for f in (d / "trial/radiographs/cam1").iterdir():
        f.unlink()
    yield "frames folder empty", ["info", d / "trial"], ["cam1", "no .tif/.tiff/.png frames"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tmp", default=None, help="work folder (default: a new temporary one)")
    a = ap.parse_args(argv)
    root = Path(a.tmp or tempfile.mkdtemp(prefix="kt_audit_"))
    root.mkdir(parents=True, exist_ok=True)
    bad = 0
    for name, args, want in cases(root):
        rc, lines, out = run_cli(args)
        last = lines[-1] if lines else ""
        if rc == 0 and want is not None:             # info: the problem is listed on stdout
            found = [x.strip() for x in out.splitlines() if all(w in x for w in want)]
            ok, last = bool(found) and not lines, (found or [""])[0]
        else:
            ok = (want is None or (len(lines) == 1 and all(w in last for w in want))) and rc != 3
        bad += not ok
        print(f"{'ok ' if ok else 'BAD'} {name:42s} exit {rc}  {len(lines)} line(s): {last.replace(str(root), '…')}")
    print(f"{bad} case(s) not as wanted")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
