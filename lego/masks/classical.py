"""A classical fallback mask generator for real data without SAM: Felzenszwalb at three scales.

A WEAK STAND-IN, not SAM. Felzenszwalb & Huttenlocher's graph segmentation (scikit-image
`felzenszwalb`) partitions the image into regions of similar colour; run at three scale parameters
it gives coarse, medium and fine partitions, tagged whole (0), part (1) and subpart (2) the way SAM's
three outputs are. Use it to run the pipeline end to end on real images when no SAM ONNX model is at
hand (`--masks classical`), never to judge the method. What differs from SAM:

- regions follow colour edges, not objects: textured objects shatter, objects that share a colour
  with their background merge;
- every pixel is covered at every scale, background included (SAM leaves the background mostly
  unmasked); regions larger than `max_area_fraction` of the image are dropped as background;
- the three scales are not nested (a fine region may straddle two coarse ones), while SAM's outputs
  for one point usually are;
- there is no confidence: every score is 1.0.

Felzenszwalb's scale `k` acts through the threshold k / |C| (|C| = region size in pixels), so the
same k gives finer regions on a larger image. `scales` are given for a reference image of
`reference_area` pixels and multiplied by ``(H*W / reference_area) ** scale_exponent``, with the
minimum region size a fixed share of the image. The exponent 0.3 was measured on the fox scene
(view 0001 at 1/4, 1/8 and 1/16 of 1080x1920): regions per scale (whole, part, subpart) were
[11, 40, 171], [4, 43, 177], [6, 34, 157] with exponent 0.25 and [11, 40, 171], [7, 48, 198],
[9, 38, 180] with 0.35, against [11, 36, 172], [3, 28, 142], [2, 17, 81] unscaled (exponent 0) and
[11, 41, 172], [20, 70, 245], [29, 88, 309] for the naive exponent 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lego.errors import ConfigError, DependencyError, ImageError
from lego.masks.maskset import MaskSet

__all__ = ["ClassicalSettings", "classical_masks"]


@dataclass
class ClassicalSettings:
    """Felzenszwalb parameters per granularity (whole, part, subpart)."""

    scales: tuple[float, float, float] = (1000.0, 300.0, 80.0)  # k at `reference_area` pixels
    min_area_fractions: tuple[float, float, float] = (0.01, 0.003, 0.001)  # smallest region, share of H*W
    sigma: float = 0.8  # Gaussian pre-smoothing (pixels)
    max_area_fraction: float = 0.9  # regions covering more of the image are dropped as background
    reference_area: int = 131072  # pixels (e.g. 512 x 256) at which `scales` apply
    scale_exponent: float = 0.3  # k grows as (H*W / reference_area) ** scale_exponent (module docstring)

    def __post_init__(self) -> None:
        self.scales = tuple(float(x) for x in self.scales)
        self.min_area_fractions = tuple(float(x) for x in self.min_area_fractions)
        if len(self.scales) != 3 or min(self.scales) <= 0:
            raise ConfigError(f"scales must be three positive numbers (whole, part, subpart), got {self.scales}")
        if len(self.min_area_fractions) != 3 or not all(0 <= f < 1 for f in self.min_area_fractions):
            raise ConfigError(f"min_area_fractions must be three numbers in [0, 1), got {self.min_area_fractions}")
        if self.sigma < 0:
            raise ConfigError(f"sigma must be >= 0, got {self.sigma}")
        if not 0 < self.max_area_fraction <= 1:
            raise ConfigError(f"max_area_fraction must lie in (0, 1], got {self.max_area_fraction}")
        if not 0 <= self.scale_exponent <= 1:
            raise ConfigError(f"scale_exponent must lie in [0, 1], got {self.scale_exponent}")
        if self.reference_area < 1:
            raise ConfigError(f"reference_area must be >= 1, got {self.reference_area}")


def classical_masks(image: np.ndarray, settings: ClassicalSettings | None = None) -> MaskSet:
    """RGB ``[H, W, 3]`` (float 0..1 or uint8) -> MaskSet of Felzenszwalb regions at three scales.

    Masks are ordered whole, part, subpart; within a scale by decreasing area.
    """
    try:
        from skimage.segmentation import felzenszwalb
    except ImportError:
        raise DependencyError("the classical mask generator needs scikit-image: pip install scikit-image "
                              "(it is part of the `train` extra)") from None
    s = settings if settings is not None else ClassicalSettings()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ImageError(f"classical masks need an RGB image [H, W, 3], got shape {image.shape}")
    rgb = image.astype(np.float64) / 255.0 if image.dtype == np.uint8 else image.astype(np.float64)
    H, W = rgb.shape[:2]
    area = H * W
    masks, gran = [], []
    for tag, (k, min_frac) in enumerate(zip(s.scales, s.min_area_fractions)):
        labels = felzenszwalb(rgb, scale=k * (area / s.reference_area) ** s.scale_exponent, sigma=s.sigma,
                              min_size=max(1, int(round(min_frac * area))))
        sizes = np.bincount(labels.reshape(-1))
        for region in np.argsort(-sizes, kind="stable"):
            if sizes[region] == 0 or sizes[region] > s.max_area_fraction * area \
                    or sizes[region] < min_frac * area:
                continue
            masks.append(labels == region)
            gran.append(tag)
    if not masks:
        return MaskSet.empty(H, W)
    return MaskSet(np.stack(masks), np.asarray(gran, np.int8), np.ones(len(masks), np.float32))
