"""A picture of one view's masks, coloured by granularity, for a person to check them at a glance.

Panels side by side: the image, then one panel per granularity (whole red, part green, subpart
blue, and unknown yellow when there are untagged masks). In a panel every mask is filled over the
dimmed image in its granularity's colour (shade varying per mask, larger masks first so smaller ones
stay visible) and outlined in white, with the panel's name and mask count on top. Small images are
enlarged (nearest neighbour) so each panel is at least 200 pixels high.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lego.errors import ImageError
from lego.masks.maskset import GRANULARITY_NAMES, MaskSet

__all__ = ["GRANULARITY_COLORS", "draw_overlay", "save_overlay"]

GRANULARITY_COLORS = {0: (230, 60, 60), 1: (60, 200, 80), 2: (60, 120, 240), -1: (230, 200, 40)}
_MIN_PANEL_HEIGHT = 200


def _outline(mask: np.ndarray) -> np.ndarray:
    """Pixels of `mask` with a 4-neighbour outside it (or on the image border)."""
    padded = np.pad(mask, 1, constant_values=False)
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~inner


def draw_overlay(image: np.ndarray, masks: MaskSet) -> np.ndarray:
    """RGB ``[H, W, 3]`` (float 0..1 or uint8) + its MaskSet -> uint8 picture ``[H', P * W', 3]``."""
    from PIL import Image, ImageDraw

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"overlay needs an RGB image [H, W, 3], got shape {image.shape}")
    if image.shape[:2] != masks.shape:
        raise ImageError(f"image is {image.shape[1]}x{image.shape[0]} but its masks are "
                         f"{masks.shape[1]}x{masks.shape[0]}")
    rgb = image.astype(np.float32) if image.dtype == np.uint8 else np.clip(image, 0, 1).astype(np.float32) * 255
    tags = [0, 1, 2] + ([-1] if (masks.granularity == -1).any() else [])
    rng = np.random.default_rng(0)
    panels = [rgb]
    for tag in tags:
        panel = rgb * 0.6 + 20.0
        idx = np.flatnonzero(masks.granularity == tag)
        idx = idx[np.argsort(-masks.areas[idx], kind="stable")]
        base = np.asarray(GRANULARITY_COLORS[tag], np.float32)
        for i in idx:
            m = masks.masks[i]
            colour = np.clip(base * rng.uniform(0.55, 1.25), 0, 255)
            panel[m] = panel[m] * 0.55 + colour * 0.45
            panel[_outline(m)] = 255.0
        panels.append(panel)
    picture = np.concatenate([np.pad(p, ((0, 0), (0, 2), (0, 0))) for p in panels], axis=1)
    scale = max(1, -(-_MIN_PANEL_HEIGHT // masks.shape[0]))
    pil = Image.fromarray(np.round(picture).astype(np.uint8))
    if scale > 1:
        pil = pil.resize((pil.width * scale, pil.height * scale), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(pil)
    panel_w = (masks.shape[1] + 2) * scale
    labels = ["image"] + [f"{GRANULARITY_NAMES[t]} ({int((masks.granularity == t).sum())})" for t in tags]
    for p, label in enumerate(labels):
        draw.rectangle([p * panel_w, 0, p * panel_w + 6 * len(label) + 6, 13], fill=(0, 0, 0))
        draw.text((p * panel_w + 3, 1), label, fill=(255, 255, 255))
    return np.asarray(pil)


def save_overlay(path: str | Path, image: np.ndarray, masks: MaskSet) -> Path:
    """Write `draw_overlay(image, masks)` as a PNG at `path`."""
    from PIL import Image

    path = Path(path)
    Image.fromarray(draw_overlay(image, masks)).save(path)
    return path
