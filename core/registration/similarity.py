"""Image similarity between a DRR and a radiograph: gradient correlation and NCC.

A radiograph is prepared once per frame and pyramid level (:func:`prepare_fixed`):
converted to a bone-bright polarity (a DRR shows bone bright; fluoroscopy shows
bone dark on a bright background; a trial decides each camera's polarity once,
:func:`decide_sequence_polarity`), its Sobel gradients computed, and the
circular field of view of an image intensifier masked. Every measure has one
signature, ``f(fixed, drr, *, roi=None, mask=None) -> float`` with +1 a perfect
match (:data:`SIMILARITY`):

* :func:`gradient_correlation` (Penney et al. 1998): the mean of the normalized
  cross-correlations of the horizontal and of the vertical Sobel gradients. The
  DRR's gradients are computed only inside the roi (fused into the sums).
* :func:`ncc`: normalized cross-correlation of intensities.

Both are invariant to ``a * I + b`` (a > 0) of either image. Images are (H, W),
pixel (u right, v down); a roi is ``(u0, v0, u1, v1)`` with exclusive ends.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

__all__ = ["FixedImage", "prepare_fixed", "PolarityDecision", "decide_polarity", "decide_sequence_polarity",
           "flat_contrast", "POLARITY_DECISION_PX", "gradient_correlation", "ncc", "footprint_mask",
           "gc_unit_vectors", "gc_fixed_unit_vector",
           "detect_fov_mask", "SIMILARITY", "POLARITIES"]

POLARITIES = ("auto", "dark_bone", "bright_bone")


@dataclass
class FixedImage:
    """A radiograph prepared for scoring (one frame, one pyramid level).

    Attributes
    ----------
    image : (H, W) float32, bone bright (``polarity_sign * raw`` plus an offset).
    gx, gy : (H, W) float32 Sobel gradients (cv2.Sobel, ksize 3) of ``image``.
    fov_mask : (H, W) bool, True inside the field of view.
    polarity_sign : +1 if the raw image already showed bone bright, -1 if inverted.
    polarity : 'bright_bone' or 'dark_bone', the raw image's polarity as decided.
    level_factor : resampling factor from the raw image (1 = full resolution).
    fov_all : True when ``fov_mask`` is all True (lets the kernels skip it).
    """

    image: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    fov_mask: np.ndarray
    polarity_sign: int
    polarity: str
    level_factor: float = 1.0
    fov_all: bool = True

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape


# --------------------------------------------------------------------------- preparation
def _to_gray_float(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2) if img.shape[2] >= 3 else img[..., 0]
    if img.ndim != 2:
        raise ValueError(f"expected a (H, W) image, got shape {img.shape}")
    return np.ascontiguousarray(img, dtype=np.float32)


def _resize(img: np.ndarray, level_factor: float) -> np.ndarray:
    H, W = img.shape
    W2 = max(1, int(round(W * level_factor)))
    H2 = max(1, int(round(H * level_factor)))
    if (W2, H2) == (W, H):
        return img
    interp = cv2.INTER_AREA if level_factor < 1 else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(img, (W2, H2), interpolation=interp), np.float32)


def detect_fov_mask(image: np.ndarray, *, black_frac: float = 0.05, margin_px: int | None = None) -> np.ndarray:
    """Auto-detect an image intensifier's circular field of view.

    Pixels within ``black_frac`` of the intensity range above the darkest level
    and connected to the image border form the outside. If the outside is
    absent (< 2 % of the image), all pixels are inside. Otherwise a circle is
    fitted to the inside region's boundary; if it explains the region (IoU >
    0.95) the mask is that circle shrunk by ``margin_px`` (default 2 px + 1 % of
    the radius, to keep the rim out of the gradients), else the inside region
    eroded by the margin.

    Returns
    -------
    (H, W) bool, True inside the field of view.
    """
    img = _to_gray_float(image)
    H, W = img.shape
    lo, hi = np.percentile(img[::2, ::2], [0.5, 99.5])
    if hi <= lo:
        return np.ones((H, W), bool)
    black = (img <= lo + black_frac * (hi - lo)).astype(np.uint8)
    n_lab, lab = cv2.connectedComponents(black, connectivity=4)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    border = border[border > 0]
    outside = np.isin(lab, border) if len(border) else np.zeros((H, W), bool)
    if outside.mean() < 0.02:
        return np.ones((H, W), bool)
    inside = ~outside
    er = cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    edge = inside & ~er.astype(bool)
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = False
    vv, uu = np.nonzero(edge)
    mask = None
    if len(uu) >= 10:
        A = np.column_stack([uu, vv, np.ones(len(uu))]).astype(float)
        b = -(uu.astype(float) ** 2 + vv.astype(float) ** 2)
        (D, E, F), *_ = np.linalg.lstsq(A, b, rcond=None)
        cu, cv = -D / 2, -E / 2
        r2 = cu * cu + cv * cv - F
        if r2 > 0:
            r = float(np.sqrt(r2))
            v, u = np.mgrid[0:H, 0:W]
            d = np.hypot(u - cu, v - cv)
            circle = d <= r
            iou = (circle & inside).sum() / max(1, (circle | inside).sum())
            if iou > 0.95:
                m = 2 + 0.01 * r if margin_px is None else margin_px
                mask = d <= r - m
    if mask is None:
        m = 2 if margin_px is None else int(margin_px)
        k = 2 * int(m) + 1
        mask = cv2.erode(inside.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) if m > 0 else inside
    if not mask.any():
        return np.ones((H, W), bool)
    return mask


#: The auto polarity is decided on the radiograph resampled to this size (px, its longer side), whatever
#: the pyramid level it is prepared for, so that every level of a frame gets the same decision.
POLARITY_DECISION_PX = 256

#: |flat-vs-textured contrast| below this (fraction of the 1-99 % intensity range): too close to call,
#: the edge-ring rule decides (:func:`_decide_polarity`).
_FLAT_CONTRAST_MIN = 0.1


def _decision_image(image, fov_mask="auto") -> tuple[np.ndarray, np.ndarray]:
    """(image, fov) resampled to :data:`POLARITY_DECISION_PX` (longer side; never enlarged), fov detected there."""
    raw = _to_gray_float(image)
    f = min(1.0, POLARITY_DECISION_PX / max(raw.shape))
    img = _resize(raw, f)
    H, W = img.shape
    if isinstance(fov_mask, str):
        fov = detect_fov_mask(img)
    elif fov_mask is None:
        fov = np.ones((H, W), bool)
    else:
        fm = np.asarray(fov_mask)
        fov = (cv2.resize(fm.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA) > 0.5
               if fm.shape != (H, W) else fm.astype(bool))
    return img, fov


def _fov_depth(fov: np.ndarray) -> np.ndarray:
    """(H, W) float32 distance (px) of each pixel of the field of view from its edge or the image border."""
    H, W = fov.shape
    pad = np.zeros((H + 2, W + 2), np.uint8)
    pad[1:-1, 1:-1] = fov
    return cv2.distanceTransform(pad, cv2.DIST_L2, 3)[1:-1, 1:-1]


def flat_contrast(img: np.ndarray, fov: np.ndarray) -> float:
    """Mean intensity of the flattest 30 % of the inner field minus that of its most textured 30 %.

    Texture is the local standard deviation in a window of about 1/64 of the
    image (3 px at 128 px, 5 px at 256, 9 px at 512: the same anatomy at every
    level); the inner field leaves out the outer 10 % of the field of view
    (vignetting and the intensifier's rim). In a radiograph (bone dark) the
    flattest pixels are the direct beam and soft tissue, brighter than the
    bones' edges and trabeculae: the contrast is > 0; in a DRR (bone bright on
    an empty background) it is < 0. Returned as a fraction of the 1-99 %
    intensity range of the field (0 for a constant image). Measured (256 px):
    +0.34..+0.50 on the wrist sample's six radiographs, +0.42..+0.57 on the
    knee sample's six, +0.51..+0.52 on the phantom; -0.10 (128 px) .. -0.33
    (512 px) on a phantom DRR; exactly the negative on inverted images.
    """
    H, W = img.shape
    dist = _fov_depth(fov)
    width = max(2.0, 0.1 * float(dist.max()))
    inner = fov & (dist > width)
    if inner.sum() < 50:
        inner = fov
    if inner.sum() < 10:
        return 0.0
    k = max(3, int(round(min(H, W) / 64)) | 1)
    m = cv2.blur(img, (k, k))
    m2 = cv2.blur(img * img, (k, k))
    sd = np.sqrt(np.maximum(m2 - m * m, 0.0))[inner]
    v = img[inner]
    p1, p99 = np.percentile(v, [1, 99])
    if p99 - p1 <= 1e-12:
        return 0.0
    lo, hi = np.percentile(sd, [30, 70])
    flat = v[sd <= lo]
    textured = v[sd >= hi] if hi > lo else v[sd > lo]
    if flat.size == 0 or textured.size == 0:
        return 0.0
    return float((flat.mean() - textured.mean()) / (p99 - p1))


def _edge_ring_rule(img: np.ndarray, fov: np.ndarray) -> str:
    """The fallback rule: a radiograph is brighter in the outer ring of its field than inside it.

    (The 10 % of the field's size nearest its edge or the image border.) When
    the two means are too close to call, the histogram decides: a median above
    the midpoint of the 1st and 99th percentiles means a bright background.
    Vignetted real radiographs are darker at the rim: there the flat-contrast
    rule (:func:`flat_contrast`) decides, not this one.
    """
    dist = _fov_depth(fov)
    width = max(2.0, 0.1 * float(dist.max()))
    ring = fov & (dist <= width)
    inner = fov & (dist > width)
    vals = img[fov]
    if vals.size == 0:
        return "bright_bone"
    p1, med, p99 = np.percentile(vals[::4] if vals.size > 4000 else vals, [1, 50, 99])
    if ring.any() and inner.any():
        diff = float(img[ring].mean() - img[inner].mean())
        if abs(diff) > 0.02 * max(float(p99 - p1), 1e-12):
            return "dark_bone" if diff > 0 else "bright_bone"
    return "dark_bone" if med > 0.5 * (p1 + p99) else "bright_bone"


def _decide_polarity(img: np.ndarray, fov: np.ndarray) -> str:
    """'dark_bone' if the image looks like a radiograph, else 'bright_bone'.

    :func:`flat_contrast` decides (flat regions bright: bone dark); within
    +/- 0.1 of 0 (e.g. piecewise-flat images), the edge-ring rule
    (:func:`_edge_ring_rule`). ``img``, ``fov``: (H, W) at the decision
    resolution (:func:`_decision_image`).
    """
    c = flat_contrast(img, fov)
    if abs(c) >= _FLAT_CONTRAST_MIN:
        return "dark_bone" if c > 0 else "bright_bone"
    return _edge_ring_rule(img, fov)


def decide_polarity(image, *, fov_mask="auto") -> tuple[str, float]:
    """(polarity, flat contrast) of one radiograph, decided at :data:`POLARITY_DECISION_PX`.

    ``image`` (H, W) any resolution; ``fov_mask`` as in :func:`prepare_fixed`.
    The decision does not depend on the pyramid level the image is prepared for.
    """
    img, fov = _decision_image(image, fov_mask)
    return _decide_polarity(img, fov), flat_contrast(img, fov)


@dataclass(frozen=True)
class PolarityDecision:
    """One camera's radiograph polarity, decided once for the whole sequence.

    Attributes
    ----------
    polarity : 'dark_bone' | 'bright_bone'.
    source : 'configured' (the run configuration named it) or 'auto'.
    frames : frame indices sampled (auto).
    votes : per sampled frame, the single-frame decision (auto).
    contrasts : per sampled frame, :func:`flat_contrast` (> 0: bone dark).
    """

    polarity: str
    source: str = "configured"
    frames: tuple = ()
    votes: tuple = ()
    contrasts: tuple = ()

    @property
    def sign(self) -> int:
        """-1 (the image is inverted for scoring) for 'dark_bone', +1 for 'bright_bone'."""
        return -1 if self.polarity == "dark_bone" else 1

    def text(self) -> str:
        """One line for ``kneetrack info`` and the GUI, e.g. 'dark_bone (auto: 3 of 3 frames, ...)'."""
        if self.source != "auto":
            return f"{self.polarity} (configured)"
        agree = sum(v == self.polarity for v in self.votes)
        med = float(np.median(self.contrasts)) if self.contrasts else float("nan")
        return (f"{self.polarity} (auto: {agree} of {len(self.votes)} frames agree at {POLARITY_DECISION_PX} px, "
                f"median flat contrast {med:+.2f})")


def decide_sequence_polarity(frames, *, max_frames: int = 15, fov_mask="auto") -> PolarityDecision:
    """The polarity of a camera's whole sequence: the majority of up to ``max_frames`` frames' decisions.

    Parameters
    ----------
    frames : sequence of (H, W) radiographs (``len`` and indexing; e.g. a
        :class:`core.io.radiographs.FrameSequence`).
    max_frames : frames sampled, evenly spread over the sequence (first and last included).
    fov_mask : as in :func:`prepare_fixed`.

    Returns
    -------
    PolarityDecision (source 'auto'); a tie is broken by the sign of the median
    flat contrast. Each frame is decided at :data:`POLARITY_DECISION_PX`, so the
    decision is the same at every pyramid level.
    """
    n = len(frames)
    if n == 0:
        raise ValueError("decide_sequence_polarity: no frames")
    idx = sorted(set(np.linspace(0, n - 1, min(n, int(max_frames))).round().astype(int).tolist()))
    votes, contrasts = [], []
    for i in idx:
        pol, c = decide_polarity(frames[i], fov_mask=fov_mask)
        votes.append(pol)
        contrasts.append(round(c, 4))
    dark = sum(v == "dark_bone" for v in votes)
    if 2 * dark == len(votes):
        pol = "dark_bone" if float(np.median(contrasts)) > 0 else "bright_bone"
    else:
        pol = "dark_bone" if 2 * dark > len(votes) else "bright_bone"
    return PolarityDecision(pol, "auto", tuple(idx), tuple(votes), tuple(contrasts))


def prepare_fixed(image, *, polarity: str = "auto", fov_mask="auto", level_factor: float = 1.0) -> FixedImage:
    """Prepare a radiograph once per frame and pyramid level.

    Parameters
    ----------
    image : (H, W) float or uint8/uint16 radiograph (row 0 = top).
    polarity : 'auto' (decide from this image at :data:`POLARITY_DECISION_PX`,
        the same at every level: :func:`decide_polarity`; a trial's cameras are
        decided once over their sequences instead, :func:`decide_sequence_polarity`),
        'dark_bone' (bone dark: invert) or 'bright_bone' (keep).
    fov_mask : 'auto' (:func:`detect_fov_mask`), None (all pixels), or a bool
        (H, W) array at full or at the level's resolution (True = inside).
    level_factor : resampling factor (0.5 = half resolution); the image is resized
        with cv2.INTER_AREA to ``(round(W f), round(H f))``, consistent with
        :meth:`core.geometry.camera.Camera.scaled`.

    Returns
    -------
    FixedImage
    """
    if polarity not in POLARITIES:
        raise ValueError(f"unknown polarity {polarity!r}; expected one of {POLARITIES}")
    raw = _to_gray_float(image)
    img = _resize(raw, float(level_factor))
    H, W = img.shape
    if isinstance(fov_mask, str):
        if fov_mask != "auto":
            raise ValueError(f"fov_mask must be 'auto', None or an array, got {fov_mask!r}")
        fov = detect_fov_mask(img)
    elif fov_mask is None:
        fov = np.ones((H, W), bool)
    else:
        fm = np.asarray(fov_mask)
        if fm.shape != (H, W):
            fm = cv2.resize(fm.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA) > 0.5
        fov = np.ascontiguousarray(fm, dtype=bool)
    if polarity == "auto":
        pol = _decide_polarity(*_decision_image(raw, fov_mask if not isinstance(fov_mask, str) else "auto"))
    else:
        pol = polarity
    sign = -1 if pol == "dark_bone" else 1
    if sign < 0:
        img = np.float32(img.max()) - img
    img = np.ascontiguousarray(img, np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    return FixedImage(image=img, gx=gx, gy=gy, fov_mask=np.ascontiguousarray(fov), polarity_sign=sign,
                      polarity=pol, level_factor=float(level_factor), fov_all=bool(fov.all()))


# --------------------------------------------------------------------------- kernels
@njit(cache=True, nogil=True)
def _ncc_from_sums(n, sa, sb, saa, sbb, sab):
    if n < 2:
        return 0.0
    va = saa - sa * sa / n
    vb = sbb - sb * sb / n
    if va <= 1e-12 * max(saa, 1e-300) or vb <= 1e-12 * max(sbb, 1e-300) or va <= 0.0 or vb <= 0.0:
        return 0.0
    return (sab - sa * sb / n) / np.sqrt(va * vb)


@njit(cache=True, fastmath=True, nogil=True)
def _ncc2_kernel(a1, b1, a2, b2, w, use_w, two):
    """NCC of (a1, b1) and, if ``two``, of (a2, b2) over weights ``w`` (0/1); their mean."""
    H, W = a1.shape
    n = 0.0
    sa1 = 0.0
    sb1 = 0.0
    saa1 = 0.0
    sbb1 = 0.0
    sab1 = 0.0
    sa2 = 0.0
    sb2 = 0.0
    saa2 = 0.0
    sbb2 = 0.0
    sab2 = 0.0
    for v in range(H):
        for u in range(W):
            ww = float(w[v, u]) if use_w else 1.0
            x = float(a1[v, u]) * ww
            y = float(b1[v, u]) * ww
            n += ww
            sa1 += x
            sb1 += y
            saa1 += x * x
            sbb1 += y * y
            sab1 += x * y
            if two:
                x2 = float(a2[v, u]) * ww
                y2 = float(b2[v, u]) * ww
                sa2 += x2
                sb2 += y2
                saa2 += x2 * x2
                sbb2 += y2 * y2
                sab2 += x2 * y2
    r = _ncc_from_sums(n, sa1, sb1, saa1, sbb1, sab1)
    if two:
        r = 0.5 * (r + _ncc_from_sums(n, sa2, sb2, saa2, sbb2, sab2))
    return r


_DUMMY_MASK = np.ones((1, 1), np.uint8)


def _prepare(fixed: FixedImage, drr, roi, mask):
    """Checked DRR, clipped roi and the roi's weight mask (fov & mask) or None."""
    H, W = fixed.image.shape
    d = np.asarray(drr)
    if d.shape != (H, W):
        raise ValueError(f"DRR shape {d.shape} != radiograph shape {(H, W)} (same pyramid level?)")
    if d.dtype != np.float32:
        d = d.astype(np.float32)
    if roi is None:
        u0, v0, u1, v1 = 0, 0, W, H
    else:
        u0, v0, u1, v1 = (int(x) for x in roi)
        u0, u1 = max(0, u0), min(W, u1)
        v0, v1 = max(0, v0), min(H, v1)
    if u1 <= u0 or v1 <= v0:
        return d, None, None
    box = (u0, v0, u1, v1)
    w = None if fixed.fov_all else fixed.fov_mask[v0:v1, u0:u1]
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != (H, W):
            raise ValueError(f"mask shape {m.shape} != image shape {(H, W)}")
        w = m[v0:v1, u0:u1] if w is None else (w & m[v0:v1, u0:u1])
    return d, box, w


def _roi_sobel(d: np.ndarray, box):
    """Sobel gx, gy of ``d`` inside ``box``, using the neighbours just outside it.

    Same values as cv2.Sobel on the whole image (reflect-101 at the image edges).
    """
    H, W = d.shape
    u0, v0, u1, v1 = box
    a0, b0 = max(0, v0 - 1), max(0, u0 - 1)
    a1, b1 = min(H, v1 + 1), min(W, u1 + 1)
    sub = d[a0:a1, b0:b1]
    r, c = v0 - a0, u0 - b0
    gx = cv2.Sobel(sub, cv2.CV_32F, 1, 0, ksize=3)[r:r + v1 - v0, c:c + u1 - u0]
    gy = cv2.Sobel(sub, cv2.CV_32F, 0, 1, ksize=3)[r:r + v1 - v0, c:c + u1 - u0]
    return gx, gy


def gradient_correlation(fixed: FixedImage, drr: np.ndarray, *, roi=None, mask=None) -> float:
    """Gradient correlation (Penney 1998) of a DRR with a prepared radiograph.

    Parameters
    ----------
    fixed : the prepared radiograph (its level must match the DRR's size).
    drr : (H, W) DRR (bone bright).
    roi : optional ``(u0, v0, u1, v1)`` pixel box (exclusive ends); only its
        pixels are scored (the DRR's Sobel gradients use the neighbours just
        outside it).
    mask : optional (H, W) bool, e.g. :func:`footprint_mask` of the DRR.

    Returns
    -------
    float in [-1, 1]: mean of the NCCs of the horizontal and the vertical
    gradients over roi & fov & mask (0 where a gradient is constant).
    """
    d, box, w = _prepare(fixed, drr, roi, mask)
    if box is None:
        return 0.0
    u0, v0, u1, v1 = box
    gx, gy = _roi_sobel(d, box)
    return float(_ncc2_kernel(fixed.gx[v0:v1, u0:u1], gx, fixed.gy[v0:v1, u0:u1], gy,
                              _DUMMY_MASK if w is None else w.view(np.uint8), w is not None, True))


def _unit(a: np.ndarray) -> np.ndarray:
    a = a - a.mean()
    n = float(np.sqrt(a @ a))
    return a / n if n > 1e-12 else np.zeros_like(a)


def _roi_weights(fixed: FixedImage, roi, mask):
    """Clipped roi box and a selector of its pixels (roi & fov & mask), flattened."""
    _, box, w = _prepare(fixed, fixed.image, roi, mask)
    if box is None:
        raise ValueError("gc_unit_vectors: empty roi")
    return box, (lambda a: a.reshape(-1)) if w is None else (lambda a: a[w])


def gc_fixed_unit_vector(fixed: FixedImage, *, roi=None, mask=None) -> np.ndarray:
    """The radiograph's part ``f`` of :func:`gc_unit_vectors` (compute it once per frame and roi)."""
    box, sel = _roi_weights(fixed, roi, mask)
    u0, v0, u1, v1 = box
    return np.concatenate([_unit(sel(fixed.gx[v0:v1, u0:u1]).astype(np.float64)),
                           _unit(sel(fixed.gy[v0:v1, u0:u1]).astype(np.float64))])


def gc_unit_vectors(fixed: FixedImage, drr: np.ndarray, *, roi=None, mask=None,
                    fixed_part: bool = True):
    """Gradient correlation as a dot product, for Gauss-Newton optimisers.

    Returns ``(d, f)``: the DRR's and the radiograph's Sobel gradients over roi
    & fov & mask, each component (horizontal, vertical) made zero-mean and
    unit-norm, concatenated: (2N,) float64 each. Then
    ``gradient_correlation = (d @ f) / 2`` and ``||d - f||^2 = 4 - 4 GC``
    (a constant DRR gradient gives a zero part). ``f`` is None unless
    ``fixed_part`` (it depends only on the radiograph and the pixels:
    :func:`gc_fixed_unit_vector` computes it once).
    """
    d, box, w = _prepare(fixed, drr, roi, mask)
    if box is None:
        raise ValueError("gc_unit_vectors: empty roi")
    gx, gy = _roi_sobel(d, box)
    sel = (lambda a: a.reshape(-1)) if w is None else (lambda a: a[w])
    dv = np.concatenate([_unit(sel(gx).astype(np.float64)), _unit(sel(gy).astype(np.float64))])
    return dv, (gc_fixed_unit_vector(fixed, roi=roi, mask=mask) if fixed_part else None)


def ncc(fixed: FixedImage, drr: np.ndarray, *, roi=None, mask=None) -> float:
    """Normalized cross-correlation of intensities; same signature as :func:`gradient_correlation`."""
    d, box, w = _prepare(fixed, drr, roi, mask)
    if box is None:
        return 0.0
    u0, v0, u1, v1 = box
    a = fixed.image[v0:v1, u0:u1]
    return float(_ncc2_kernel(a, d[v0:v1, u0:u1], a, a, _DUMMY_MASK if w is None else w.view(np.uint8),
                              w is not None, False))


def footprint_mask(drr: np.ndarray, *, dilate_px: int = 3) -> np.ndarray:
    """(H, W) bool: pixels where the DRR is non-zero, dilated by a disc of ``dilate_px``."""
    m = (np.asarray(drr) > 0).astype(np.uint8)
    if dilate_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        m = cv2.dilate(m, k)
    return m.astype(bool)


#: Similarity measures by name, one signature: ``f(fixed, drr, *, roi=None, mask=None) -> float``.
SIMILARITY = {"gc": gradient_correlation, "ncc": ncc}
