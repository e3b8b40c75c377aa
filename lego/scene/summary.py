"""Plain-data summaries of a scene and of a Gaussian field (what `lego inspect` prints)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from lego.scene.gaussians import Gaussians
from lego.scene.record import SceneRecord

__all__ = ["summarize_gaussians", "summarize_scene"]


def summarize_gaussians(g: Gaussians) -> dict:
    """Count, SH degree, bounding box (min/max and 1st/99th percentiles of the centres), scale and opacity medians."""
    means = g.means.detach().double().cpu().numpy()
    out = {"count": len(g), "sh_degree": g.sh_degree, "extras": sorted(g.extras)}
    if len(g):
        out.update(
            bbox_min=means.min(0).round(4).tolist(), bbox_max=means.max(0).round(4).tolist(),
            bbox_p01=np.percentile(means, 1, axis=0).round(4).tolist(),
            bbox_p99=np.percentile(means, 99, axis=0).round(4).tolist(),
            median_scale=round(float(g.scales.detach().double().median()), 6),
            median_opacity=round(float(g.opacities.detach().double().median()), 4),
        )
    return out


def _range(values: np.ndarray) -> list[float]:
    return [float(f"{values.min():.6g}"), float(f"{values.max():.6g}")]


def summarize_scene(record: SceneRecord) -> dict:
    """What a person checking a scene wants to know: format, cameras, intrinsics, what is missing."""
    cams = record.cameras
    Ks = cams.Ks.double().numpy()
    sizes = Counter(f"{w}x{h}" for w, h in zip(cams.widths.tolist(), cams.heights.tolist()))
    distortion = getattr(record, "distortion", None)
    masks = sorted(p.stem for p in record.masks_dir.glob("*.npz")) if record.masks_dir else []
    names = set(cams.names)
    centers = cams.centers.double().numpy()
    out = {
        "root": str(record.root),
        "format": record.format,
        "cameras": len(cams),
        "downscale": record.downscale,
        "image_sizes": dict(sizes),
        "intrinsics": {"fx": _range(Ks[:, 0, 0]), "fy": _range(Ks[:, 1, 1]), "cx": _range(Ks[:, 0, 2]),
                       "cy": _range(Ks[:, 1, 2])},
        "distortion": None if distortion is None else {
            "views": int((np.abs(distortion) > 0).any(1).sum()),
            "k1": _range(distortion[:, 0]), "k2": _range(distortion[:, 1]), "p1": _range(distortion[:, 2]),
            "p2": _range(distortion[:, 3]), "k3": _range(distortion[:, 4]),
            "handling": "undistorted when images are read",
        },
        "camera_centers_bbox": [centers.min(0).round(3).tolist(), centers.max(0).round(3).tolist()],
        "missing_images": list(record.missing_images),
        "background": list(record.background),
        "gaussians": None if record.gaussians is None else {
            "path": str(record.gaussians_path), **summarize_gaussians(record.gaussians)},
        "masks": None if record.masks_dir is None else {
            "dir": str(record.masks_dir), "files": len(masks),
            "views_without_masks": sorted(names - set(masks))},
        "depth_maps": record.depth_paths is not None,
        "points": None if record.points is None else len(record.points.xyz),
        "extra": {k: v for k, v in record.extra.items() if isinstance(v, (int, float, str))},
    }
    return out
