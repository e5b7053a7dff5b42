"""DRR speed per bone at 128^2, 256^2, 512^2 for ray marching and splatting.

Run: ``python benchmarks/bench_drr.py [--runs 30] [--bone auto|phantom|synthetic]``.
Prints the median (and min) ms of ``--runs`` renders after warm-up, and the mean
relative difference between the two methods in the bone area (pixels above 10 %
of the maximum). Targets (2-core machine): one bone at 256^2 <= 2 ms
by splatting, <= 20 ms by ray marching.

Bones: core.phantom's femur and tibia (0.8 mm voxels, 200-300k bone voxels),
at their neutral pose in its medio-lateral camera (source 1100 mm from the
knee, each bone ~55 % of the image height); or (``--bone synthetic``, or when
core.phantom is absent) a synthetic distal femur built here: a hollow cortical
cylinder shaft plus an ellipsoidal condylar end with a cortical shell and
cancellous interior, 0.8 mm voxels, 342k bone voxels, seen from 1000 mm and
filling ~60 % of the image height.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import median_ms  # noqa: E402
from core.geometry import transforms as tf  # noqa: E402
from core.geometry.camera import Camera  # noqa: E402
from core.render.drr import DrrBone, projected_bbox, render_drr  # noqa: E402
from core.geometry.volume import Volume  # noqa: E402


def bone_like_volume(spacing_mm: float = 0.8) -> Volume:
    """Synthetic distal femur, model frame centred on the grid, long axis +z (mm)."""
    ext = np.array([90.0, 70.0, 190.0])
    n = np.ceil(ext / spacing_mm).astype(int)
    ax = [(np.arange(k) - (k - 1) / 2) * spacing_mm for k in n]
    X, Y, Z = np.meshgrid(*ax, indexing="ij")
    hu = np.full(n, -50.0, np.float32)        # soft tissue, dropped by the threshold
    # condyles: ellipsoid centred at z = -55 mm
    e = (X / 40.0) ** 2 + (Y / 30.0) ** 2 + ((Z + 55.0) / 28.0) ** 2
    e_in = (X / 37.0) ** 2 + (Y / 27.0) ** 2 + ((Z + 55.0) / 25.0) ** 2
    hu[e <= 1.0] = 1300.0
    hu[e_in <= 1.0] = 350.0
    # shaft: hollow cylinder from z = -55 to z = +90 mm
    r = np.sqrt(X ** 2 + (Y / 0.9) ** 2)
    shaft = (Z > -55.0) & (Z < 90.0)
    hu[shaft & (r <= 14.0)] = 1400.0
    hu[shaft & (r <= 9.5) & ~(e_in <= 1.0)] = 0.0
    return Volume.from_spacing(hu, [spacing_mm] * 3, origin_mm=[-(k - 1) / 2 * spacing_mm for k in n])


def bench_camera(W: int = 512, bone_len_mm: float = 175.0, distance_mm: float = 1000.0) -> Camera:
    f = 0.6 * W * distance_mm / bone_len_mm
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (W - 1) / 2], [0, 0, 1.0]])
    return Camera(K, np.eye(3), [0.0, 0.0, 0.0], W, W, "bench")


def bench_pose(distance_mm: float = 1000.0) -> np.ndarray:
    # long axis (model z) along image v, a lateral-ish view with some tilt
    R = tf.pose_from_params([0, 0, 0, 90.0, 0, 0])[:3, :3]
    R = tf.pose_from_params([0, 0, 0, 0, 0, 8.0])[:3, :3] @ tf.pose_from_params([0, 0, 0, 0, 15.0, 0])[:3, :3] @ R
    return tf.make_pose(R, [5.0, 10.0, distance_mm])


def _cases(source: str):
    """[(label, DrrBone, T_world_from_model, Camera at 512 px)]."""
    if source in ("auto", "phantom"):
        try:
            from core.phantom import make_knee, make_setup
        except ImportError:
            if source == "phantom":
                raise
        else:
            knee = make_knee(voxel_size_mm=0.8)
            cam = make_setup("ml", image_size_px=512).cameras[0]
            return [(f"phantom {b}", DrrBone.from_volume(knee.volumes[b], name=b), np.eye(4), cam)
                    for b in ("femur", "tibia")]
    vol = bone_like_volume()
    return [("synthetic femur", DrrBone.from_volume(vol, name="femur"), bench_pose(), bench_camera(512))]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--bone", choices=("auto", "phantom", "synthetic"), default="auto",
                    help="core.phantom's knee (auto: if available) or the synthetic femur built here")
    args = ap.parse_args(argv)
    import os

    import numba
    t0 = time.perf_counter()
    cases = _cases(args.bone)
    print(f"bones built in {time.perf_counter() - t0:.1f} s; numba threads {numba.get_num_threads()}; "
          f"{args.runs} runs per figure after warm-up; load average before: {os.getloadavg()[0]:.2f}")
    print(f"{'bone':>16} {'size':>6} {'bbox px':>8} {'raymarch ms':>17} {'splat ms':>17} {'splat vs ray':>13}")
    print(f"{'':>16} {'':>6} {'':>8} {'median (min)':>17} {'median (min)':>17} {'mean rel diff':>13}")
    for label, bone, T, cam0 in cases:
        for W in (128, 256, 512):
            cam = cam0.scaled(W / cam0.width_px)
            box = projected_bbox(bone, T, cam)
            out = np.zeros(cam.shape, np.float32)
            rm = median_ms(lambda: render_drr([bone], [T], cam, method="raymarch", out=out), args.runs)
            sp = median_ms(lambda: render_drr([bone], [T], cam, method="splat", out=out), args.runs)
            a = render_drr([bone], [T], cam, method="raymarch")
            b = render_drr([bone], [T], cam, method="splat")
            m = a > 0.1 * a.max()
            rel = float(np.mean(np.abs(b[m] - a[m]) / a[m]))
            print(f"{label:>16} {W:>4}^2 {(box[2] - box[0]) * (box[3] - box[1]):>8d} "
                  f"{rm[0]:>8.2f} ({rm[1]:>6.2f}) {sp[0]:>8.2f} ({sp[1]:>6.2f}) {100 * rel:>11.1f} %")
        print(f"{label:>16}: {bone.n_voxels} bone voxels, splat point lists "
              f"{[len(lv.weight_mm2) for lv in bone.splat_levels]} + runs "
              f"{ {f: len(lv.weight_mm2) for f, lv in bone.block_cache.items()} }")
    print(f"load average after: {os.getloadavg()[0]:.2f} (2 cores: with other work running, numba's OpenMP "
          f"threads wait for a core and the medians grow several-fold; try OMP_WAIT_POLICY=PASSIVE)")


if __name__ == "__main__":
    main()
