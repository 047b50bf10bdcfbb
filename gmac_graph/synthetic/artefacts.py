"""What real RGB-D sensors do to a clean rendering: the artefacts the synthetic generator adds.

Each artefact is a pure function of a rendered depth map (metres, 0 invalid) or image and a random
generator, so that every kind can be switched on alone and tested alone:

- ``speckle``: scattered invalid pixels (0.5-5 % of them), as structured-light and ToF sensors drop
  isolated pixels where the pattern is not decoded;
- ``edges``: at occlusion edges a band of holes on the far side and *flying pixels* (depths between
  the foreground and the background) mixed into it;
- ``holes``: missing regions (black or shiny surfaces) as blobs of invalid depth;
- ``far``: walls pushed to 4-8 m, where the structured-light noise (growing with depth squared) is
  several centimetres (the room is enlarged by the generator, the noise model is the usual one);
- ``correlated``: depth error that is not independent per pixel: a fixed pattern per camera (a
  smooth relative scale error of a few tenths of a percent, the same in every frame) and per-frame
  noise correlated over a few pixels;
- ``lowtex``: images with little texture (contrast cut to a fifth, sensor noise added).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

ARTEFACTS: tuple[str, ...] = ("speckle", "edges", "holes", "far", "correlated", "lowtex")


def check_artefacts(names: tuple[str, ...]) -> tuple[str, ...]:
    """``names`` with ``"all"`` expanded; unknown names raise ``ValueError``."""
    out: list[str] = []
    for n in names:
        if n == "all":
            out.extend(a for a in ARTEFACTS if a not in out)
        elif n in ARTEFACTS:
            if n not in out:
                out.append(n)
        else:
            raise ValueError(f"artefacts: expected names from {[*ARTEFACTS, 'all']}, got {n!r}")
    return tuple(out)


def speckle(depth: FloatArray, fraction: float, rng: np.random.Generator) -> FloatArray:
    """Drop ``fraction`` of the pixels at random."""
    out = depth.copy()
    out[rng.random(depth.shape) < fraction] = 0.0
    return out


def occlusion_edges(depth: FloatArray, rng: np.random.Generator, band_px: int = 2) -> FloatArray:
    """Holes and flying pixels along depth discontinuities: within ``band_px`` of a jump, about
    half of the pixels become invalid and a third take a depth between the two sides."""
    valid = depth > 0
    big = np.where(valid, depth, 0.0).astype(np.float32)
    far = np.where(valid, depth, 1e4).astype(np.float32)
    k = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
    z_max = cv2.dilate(big, k).astype(np.float64)
    z_min = cv2.erode(far, k).astype(np.float64)
    jump = valid & (z_max - z_min > 0.04 + 0.03 * z_min)
    r = rng.random(depth.shape)
    out = depth.copy()
    out[jump & (r < 0.5)] = 0.0
    flying = jump & (r >= 0.5) & (r < 0.85)
    mix = rng.random(int(flying.sum()))
    out[flying] = z_min[flying] + mix * (z_max[flying] - z_min[flying])
    return out


def missing_regions(depth: FloatArray, rng: np.random.Generator, n_max: int = 5) -> FloatArray:
    """1..``n_max`` elliptic blobs of invalid depth, 8-50 px across (dark or shiny surfaces)."""
    H, W = depth.shape
    mask = np.zeros((H, W), np.uint8)
    for _ in range(int(rng.integers(1, n_max + 1))):
        centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        axes = (int(rng.integers(4, 25)), int(rng.integers(4, 25)))
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    out = depth.copy()
    out[mask > 0] = 0.0
    return out


def fixed_pattern(shape: tuple[int, int], amplitude: float, rng: np.random.Generator) -> FloatArray:
    """A smooth relative depth error field (H, W) of about ``amplitude`` (e.g. 0.003 = 0.3 %),
    from a coarse random grid upsampled bicubically."""
    H, W = shape
    coarse = rng.standard_normal((5, 7)).astype(np.float32)
    field = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    field *= amplitude / max(float(np.std(field)), 1e-12)
    return field


def correlated_noise(shape: tuple[int, int], rng: np.random.Generator, corr_px: float = 3.0) -> FloatArray:
    """Unit-variance Gaussian noise correlated over ``corr_px`` pixels (a Gaussian-blurred white
    field, renormalized)."""
    white = rng.standard_normal(shape).astype(np.float32)
    blurred = cv2.GaussianBlur(white, (0, 0), corr_px).astype(np.float64)
    out: FloatArray = blurred / max(float(np.std(blurred)), 1e-12)
    return out


def low_texture(
    image: NDArray[np.uint8], rng: np.random.Generator, contrast: float = 0.2
) -> NDArray[np.uint8]:
    """Texture contrast cut to ``contrast`` about a heavily blurred copy, plus 2 DN of sensor noise."""
    img = image.astype(np.float32)
    base = cv2.GaussianBlur(img, (0, 0), 12.0)
    out = base + contrast * (img - base) + rng.normal(0.0, 2.0, img.shape).astype(np.float32)
    return np.asarray(np.clip(np.rint(out), 0, 255), dtype=np.uint8)
