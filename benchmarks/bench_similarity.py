"""Gradient correlation / NCC speed at 128^2, 256^2, 512^2.

Run: ``python benchmarks/bench_similarity.py [--runs 50]``. Prints the median ms
(after warm-up) of one score with the fixed image's gradients precomputed, over
the whole image and over a bone-sized roi (~40 % of the pixels) with a DRR
footprint mask; and the once-per-frame ``prepare_fixed`` cost. Speed note: GC
about 0.1 ms at 256^2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import median_ms  # noqa: E402
from core.registration.similarity import footprint_mask, gradient_correlation, ncc, prepare_fixed  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"median of {args.runs} runs after warm-up, ms")
    print(f"{'size':>6} {'GC full':>8} {'GC roi+mask':>12} {'NCC full':>9} {'prepare_fixed':>14}")
    for S in (128, 256, 512):
        v, u = np.mgrid[0:S, 0:S]
        drr = np.exp(-((u - S / 2) ** 2 / (0.05 * S * S) + (v - S / 2) ** 2 / (0.2 * S * S))).astype(np.float32)
        drr[drr < 0.05] = 0
        radio = (1.0 - 0.7 * np.roll(drr, 2, axis=1) + 0.02 * rng.standard_normal((S, S))).astype(np.float32)
        fixed = prepare_fixed(radio, fov_mask=None)
        roi = (S // 5, S // 10, 4 * S // 5, 9 * S // 10)
        mask = footprint_mask(drr, dilate_px=3)
        gc_full = median_ms(lambda: gradient_correlation(fixed, drr), args.runs)[0]
        gc_roi = median_ms(lambda: gradient_correlation(fixed, drr, roi=roi, mask=mask), args.runs)[0]
        ncc_full = median_ms(lambda: ncc(fixed, drr), args.runs)[0]
        prep = median_ms(lambda: prepare_fixed(radio), max(5, args.runs // 5))[0]
        print(f"{S:>4}^2 {gc_full:>8.3f} {gc_roi:>12.3f} {ncc_full:>9.3f} {prep:>14.2f}")


if __name__ == "__main__":
    main()
