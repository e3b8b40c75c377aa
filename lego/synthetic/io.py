"""Writing and reading synthetic scene directories (what `lego synth` produces).

A scene directory is readable by the scene loaders exactly like a real capture, plus ground truth:

```
transforms.json        instant-ngp / nerfstudio: fl_x fl_y cx cy w h, frames with file_path
                       "images/<stem>.png", OpenGL camera-to-world transform_matrix, depth_file_path
images/<stem>.png      RGB renders (the preset's background colour behind the objects)
depth/<stem>.npy       float32 [H, W] expected depth along the camera z (metres), 0 where empty
gaussians.ply          the Gaussian field (INRIA 3DGS PLY, `lego.scene.ply.write_ply`)
masks/<stem>.npz       simulated SAM masks of each view (`lego.masks.maskset.MaskSet.save`)
gt.json                ground truth: nodes (id, label, depth, parent, template, object), relation
                       triples, per-object info, view names and kinds, generation settings, the
                       sensor profiles (sam_profile, encoder_profile; sam and encoder: their settings)
gt/gaussians.npz       ids [N, D+1] int32: every Gaussian's node at every depth
gt/<stem>.npz          maps [D+1, H, W] int32: every pixel's node at every depth (-1 = background)
contributions/<stem>.npz   optional (``contributions=True``): the renders' top-K contributions
                       (`lego.render.contributions.Contributions.save`), to skip re-rendering
contact_sheet.png      a few views with their GT level maps and simulated SAM masks
```

No file is pickled. The directory is written under a temporary name beside `out` and renamed into
place at the end, so an interrupted run leaves no half-written scene and a rejected call writes
nothing. `load_ground_truth` is the reader the metrics of later stages use.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import ConfigError, SceneError
from lego.masks.maskset import MaskSet
from lego.scene.cameras import viewmat_to_opengl_c2w
from lego.synthetic.groundtruth import GroundTruth
from lego.synthetic.render import ViewRender
from lego.synthetic.world import World

__all__ = ["write_scene", "load_ground_truth", "load_masks", "synthesize", "SynthSummary", "transforms_json"]

_MAP_METHOD = "top-k nested vote over rasterizer contributions (lego.synthetic.render)"


def transforms_json(world: World) -> dict:
    """The instant-ngp / nerfstudio ``transforms.json`` of a world (OpenGL camera-to-world poses)."""
    cams = world.cameras
    K = cams.Ks[0].double()
    w, h = cams.size(0)
    frames = []
    for v, name in enumerate(cams.names):
        c2w = viewmat_to_opengl_c2w(cams.viewmats[v])
        frames.append({
            "file_path": f"images/{name}.png",
            "depth_file_path": f"depth/{name}.npy",
            "transform_matrix": [[round(float(x), 8) for x in row] for row in c2w.tolist()],
            "kind": world.camera_kinds[v],
        })
    return {
        "camera_model": "PINHOLE",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "w": int(w), "h": int(h),
        "ply_file_path": "gaussians.ply",
        "lego_synth": {"preset": world.preset.name, "seed": world.seed, "background": list(world.preset.background)},
        "frames": frames,
    }


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"output directory {out} is not empty; pass overwrite=True (--overwrite) to replace it")


def write_scene(out: str | Path, world: World, renders: list[ViewRender], masksets: list[MaskSet], *,
                overwrite: bool = False, sam_settings: dict | None = None, contact_views: int = 4,
                contributions: bool = False) -> Path:
    """Write the scene directory `out` (layout in the module docstring); returns its path."""
    from PIL import Image

    from lego.scene.ply import write_ply
    from lego.synthetic.contact import contact_sheet

    out = Path(out)
    _check_out(out, overwrite)
    V = len(world.cameras)
    if len(renders) != V or len(masksets) != V:
        raise ConfigError(f"{V} cameras but {len(renders)} renders and {len(masksets)} mask sets")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes 0700; give the scene the permissions mkdir would
    try:
        for sub in ("images", "depth", "masks", "gt") + (("contributions",) if contributions else ()):
            (tmp / sub).mkdir()
        truth = world.truth
        for v, (name, r, ms) in enumerate(zip(world.cameras.names, renders, masksets)):
            Image.fromarray(np.round(r.image * 255).astype(np.uint8)).save(tmp / "images" / f"{name}.png")
            np.save(tmp / "depth" / f"{name}.npy", r.depth.astype(np.float32))
            ms.save(tmp / "masks" / f"{name}.npz")
            if contributions:
                r.contributions.save(tmp / "contributions" / f"{name}.npz")
            truth.maps[v] = r.maps
        truth.meta.update({"map_method": _MAP_METHOD, "sam": sam_settings or {},
                           "n_gaussians": len(world.gaussians), "preset_settings": _preset_json(world)})
        truth.save(tmp)
        write_ply(tmp / "gaussians.ply", world.gaussians)
        (tmp / "transforms.json").write_text(json.dumps(transforms_json(world), indent=1))
        contact_sheet(tmp / "contact_sheet.png", truth, [r.image for r in renders], masksets, world.camera_kinds,
                      n_views=contact_views)
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            out.rename(trash / out.name)
            tmp.rename(out)
            shutil.rmtree(trash)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    truth.scene_dir = out
    return out


def _preset_json(world: World) -> dict:
    return {k: v for k, v in dataclasses.asdict(world.preset).items() if k not in ("name", "description")}


def load_ground_truth(scene_dir: str | Path, downscale: int = 1) -> GroundTruth:
    """The ground truth of a scene written by `lego synth`: nodes and labels, relations, per-Gaussian
    node ids at every depth (`gaussians_at`), per-view maps (`view_map`, loaded lazily, subsampled
    to match ``load_scene(scene_dir, downscale=k)``)."""
    return GroundTruth.load(scene_dir, downscale)


def load_masks(scene_dir: str | Path) -> list[MaskSet]:
    """The simulated SAM MaskSets of every view of a scene written by `lego synth`, in view order."""
    truth = load_ground_truth(scene_dir)
    masks_dir = Path(scene_dir) / "masks"
    if not masks_dir.is_dir():
        raise SceneError(f"{scene_dir} has no masks/ directory")
    return [MaskSet.load(masks_dir / f"{name}.npz") for name in truth.view_names]


@dataclass
class SynthSummary:
    """What `synthesize` did (the `lego synth --json` output)."""

    out: str
    preset: str
    seed: int
    resolution: int
    n_gaussians: int
    n_views: int
    view_kinds: dict
    n_nodes: int
    max_depth: int
    n_objects: int
    n_relations: dict
    n_masks: int
    masks_by_granularity: dict
    sam_profile: str
    encoder_profile: str
    granularity_shift: dict
    mask_statistics: dict  # `lego.synthetic.sensors.MaskStats` of the scene's masks
    seconds: dict = field(default_factory=dict)


def synthesize(out: str | Path, preset: str = "tabletop", seed: int = 0, *, resolution: int | None = None,
               sam_profile: str = "realistic", encoder_profile: str = "realistic", overwrite: bool = False,
               quiet: bool = False, backend: str = "auto", contributions: bool = False) -> SynthSummary:
    """Generate, render, simulate SAM on, and write one synthetic scene directory. The profiles
    (`lego.synthetic.sensors.SamNoise.profile`, `lego.synthetic.encoder.EncoderMix.profile`) are
    recorded in gt.json: the masks are made with the SAM's, and the scene's simulated encoder
    (`SyntheticEncoder.from_scene`, what a build of the scene uses) reads the encoder's back."""
    from rich.console import Console

    from lego.synthetic.encoder import EncoderMix
    from lego.synthetic.render import render_world
    from lego.synthetic.sensors import SamModel, SamNoise, granularity_shift, mask_statistics, simulate_sam
    from lego.synthetic.world import generate

    from lego.render.rasterize import check_backend

    out = Path(out)
    _check_out(out, overwrite)
    check_backend(backend)  # before the world is built
    model = SamModel(noise=SamNoise.profile(sam_profile))
    mix = EncoderMix.profile(encoder_profile)
    console = Console(stderr=True, quiet=quiet, markup=False, highlight=False)
    t0 = time.perf_counter()
    world = generate(preset, seed, resolution=resolution)
    t1 = time.perf_counter()
    console.print(f"[synth] {preset} seed {seed}: {len(world.gaussians)} Gaussians, {len(world.truth)} nodes, "
                  f"{len(world.cameras)} views at {world.preset.resolution} px ({t1 - t0:.1f} s)")
    renders = render_world(world, quiet=quiet, backend=backend)
    for v, r in enumerate(renders):
        world.truth.maps[v] = r.maps
    t2 = time.perf_counter()
    console.print(f"[synth] rendered {len(renders)} views ({t2 - t1:.1f} s)")
    images = [np.round(r.image * 255) / 255 for r in renders]  # what images/ holds: masks reproduce from the files
    masksets = simulate_sam(world.truth, seed, model, images=images)
    shift = granularity_shift(masksets, world.truth)
    stats = mask_statistics(masksets, world.truth)
    t3 = time.perf_counter()
    n_masks = sum(len(m) for m in masksets)
    console.print(f"[synth] simulated SAM: {n_masks} masks, granularity shift {shift.fraction:.2f} of "
                  f"{shift.n_nodes} nodes seen twice ({t3 - t2:.1f} s)")
    world.truth.meta.update({"sam_profile": sam_profile, "encoder_profile": encoder_profile, "encoder": mix.to_json()})
    write_scene(out, world, renders, masksets, overwrite=overwrite, sam_settings=model.to_json(),
                contributions=contributions)
    t4 = time.perf_counter()
    console.print(f"[synth] wrote {out} ({t4 - t3:.1f} s)")
    grans = np.concatenate([m.granularity for m in masksets]) if masksets else np.zeros(0, np.int8)
    rel = {}
    for _, r, _ in world.truth.relations:
        rel[r] = rel.get(r, 0) + 1
    kinds = {}
    for k in world.camera_kinds:
        kinds[k] = kinds.get(k, 0) + 1
    return SynthSummary(
        str(out), world.preset.name, seed, world.preset.resolution, len(world.gaussians), len(world.cameras), kinds,
        len(world.truth), world.truth.max_depth, len(world.truth.objects), rel, n_masks,
        {str(g): int((grans == g).sum()) for g in (0, 1, 2)}, sam_profile, encoder_profile, shift.to_json(),
        stats.to_json(),
        {"generate": round(t1 - t0, 2), "render": round(t2 - t1, 2), "sam": round(t3 - t2, 2),
         "write": round(t4 - t3, 2), "total": round(t4 - t0, 2)},
    )
