"""Camera rigs of the synthetic world: rings at several distances plus close-ups of objects.

The same part must cover very different image areas across views (the view dependence of Fig. 2a
of the paper), so a rig has (in this order, which is also the order of the view names):

- rings around the scene at three or more distances (``far``, ``mid``, ``near``; a preset gives
  each ring's distance as a multiple of the *fit distance* at which the scene's bounding sphere
  fills the image, its elevation and its number of views); near rings look at a point shifted
  towards the camera so that their views show different objects;
- one ``close-up`` per object (but those of the templates in `closeup_skip`): its bounding sphere
  fills `closeup_fill` of the half image; objects with ``DEEP_LEVELS`` or more levels (flowerpot,
  bear) get a second one from another azimuth, 1.25 times closer, since they are the ones whose
  SAM granularity can shift;
- one ``detail`` view per object with three or more levels, aimed at its part with the deepest
  subtree (the bouquet, the bear's head, ...) which fills `detail_fill` of the half image.

Close-up azimuths are chosen among 16 candidates to avoid cameras inside other objects and lines
of sight through their bounding boxes. Cameras use `lego.scene.cameras.look_at` (OpenCV
world-to-camera, +z world up), square images, fx = fy, principal point at the centre.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from lego.scene.cameras import Cameras, look_at
from lego.synthetic.groundtruth import GroundTruth

__all__ = ["make_rig", "intrinsics", "RING_NAMES"]

RING_NAMES = ("far", "mid", "near", "nearer", "nearest")
DEEP_LEVELS = 4  # objects at least this deep get a second, closer close-up


def intrinsics(resolution: int, fov_deg: float) -> torch.Tensor:
    """``[3, 3]`` pinhole intrinsics of a square image with horizontal field of view `fov_deg`."""
    f = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, resolution / 2], [0.0, f, resolution / 2], [0.0, 0.0, 1.0]])


def _ray_hits_box(origin: np.ndarray, target: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the segment origin -> target passes through the box [lo, hi] (slab test)."""
    d = target - origin
    t0, t1 = 0.0, 0.98  # stop just short of the target
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if not lo[k] <= origin[k] <= hi[k]:
                return False
            continue
        a, b = (lo[k] - origin[k]) / d[k], (hi[k] - origin[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
        if t0 > t1:
            return False
    return True


def _sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = points.min(0), points.max(0)
    c = 0.5 * (lo + hi)
    return c, float(np.linalg.norm(points - c, axis=1).max())


def _closeup(centre, radius, fill, fov, boxes, skip, rng, elev_range=(22.0, 45.0)):
    """Eye position for a close-up of a sphere (centre, radius), avoiding the other objects' boxes."""
    dist = max(radius / (fill * math.tan(math.radians(fov) / 2)), 1.5 * radius, 0.15)
    start = rng.uniform(0, 2 * math.pi)
    elev = math.radians(rng.uniform(*elev_range))
    best, best_score = None, None
    for k in range(16):
        az = start + 2 * math.pi * k / 16
        eye = centre + dist * np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
        score = 0
        for i, (lo, hi) in enumerate(boxes):
            if i in skip:
                continue
            inside = np.all(eye > lo - 0.05) and np.all(eye < hi + 0.05)
            score += 10 * inside + _ray_hits_box(eye, centre, lo, hi) + _ray_hits_box(eye, centre + [0, 0, 0.6 * radius], lo, hi)
        if best_score is None or score < best_score:
            best, best_score = eye, score
        if score == 0:
            break
    return best


def make_rig(truth: GroundTruth, means: np.ndarray, leaf: np.ndarray, preset, seed: int) -> tuple[Cameras, list[str]]:
    """Cameras (and each view's kind) for a generated scene (`means [N, 3]`, `leaf [N]`)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    fov, res = preset.fov_deg, preset.resolution
    target = np.median(means, axis=0)
    radius = float(np.linalg.norm(means - target, axis=1).max())
    fit = radius / math.tan(math.radians(fov) / 2)
    eyes, targets, kinds = [], [], []
    for r, (mult, elev_deg, n) in enumerate(preset.rings):
        phase = rng.uniform(0, 2 * math.pi)
        elev = math.radians(elev_deg)
        shift = 0.45 * radius * max(0.0, 1.0 - mult) / 0.5  # near rings look towards their own side
        for k in range(n):
            az = phase + 2 * math.pi * k / n
            horiz = np.array([math.cos(az), math.sin(az), 0.0])
            t = target + min(shift, 0.5 * radius) * horiz
            eyes.append(t + mult * fit * (math.cos(elev) * horiz + np.array([0, 0, math.sin(elev)])))
            targets.append(t)
            kinds.append(RING_NAMES[min(r, len(RING_NAMES) - 1)])

    obj_of_leaf = np.array([n.object for n in truth.nodes])[leaf]
    objects = [n for n in truth.nodes if n.depth == 1]
    spheres, boxes = [], []
    for o in objects:
        pts = means[obj_of_leaf == o.id]
        spheres.append(_sphere(pts))
        boxes.append((pts.min(0), pts.max(0)))
    for i, o in enumerate(objects):
        if o.template in preset.closeup_skip:
            continue
        c, rad = spheres[i]
        deep = truth.subtree_depth(o.id) >= DEEP_LEVELS
        for fill in (preset.closeup_fill, 1.25 * preset.closeup_fill)[: 1 + deep]:
            eyes.append(_closeup(c, rad, fill, fov, boxes, {i}, rng))
            targets.append(c)
            kinds.append("close-up")
    for i, o in enumerate(objects):
        if truth.subtree_depth(o.id) < 3:
            continue
        parts = truth.children(o.id)
        part = max(parts, key=lambda c: (truth.subtree_depth(c), int((truth.gaussian_ids[:, 2] == c).sum())))
        pts = means[truth.gaussian_ids[:, 2] == part]
        c, rad = _sphere(pts)
        eyes.append(_closeup(c, rad, preset.detail_fill, fov, boxes, {i}, rng, (30.0, 55.0)))
        targets.append(c)
        kinds.append("detail")

    V = len(eyes)
    viewmats = torch.stack([look_at(torch.as_tensor(e), torch.as_tensor(t)) for e, t in zip(eyes, targets)])
    K = intrinsics(res, fov)
    cams = Cameras(viewmats, K.expand(V, 3, 3).clone(), torch.full((V,), res), torch.full((V,), res),
                   [f"view_{i:04d}" for i in range(V)])
    return cams, kinds
