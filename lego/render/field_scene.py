"""A scene folder made from a bare Gaussian field: its camera rig and the views it renders.

``lego build --gaussians FIELD.ply`` without a scene folder: `write_field_scene` places cameras
(`lego.scene.rig`: an orbit or inside-out rig, detected from the field, or a transforms.json's
cameras), renders every view from the field itself with the project's rasterizer (RGB from its
spherical harmonics over a black background) and writes an instant-ngp scene folder::

    OUT/transforms.json      per-frame fl_x fl_y cx cy w h, OpenGL camera-to-world poses,
                             ply_file_path (the field), lego_field_scene (what made the folder)
    OUT/images/<view>.png    the renders

so the folder is an ordinary scene: `lego build OUT`, `lego render OUT --view V`, masks saved for
its views (`lego masks OUT`, ``--masks files:DIR``). A folder this function wrote for the same field
(content digest) and the same rig is reused as it is; one it wrote for another field or rig is
rewritten; any other non-empty folder is refused, before anything is written.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lego.errors import ConfigError

__all__ = ["FieldScene", "write_field_scene", "MARKER"]

MARKER = "lego_field_scene"  # the transforms.json key that marks a folder written here


@dataclass
class FieldScene:
    root: Path  # the scene folder
    cameras: str  # how the cameras were made (kind and reason)
    n_views: int
    reused: bool  # the folder already held these renders


def _marker(out: Path) -> dict | None:
    """The marker of a folder written here, None for an absent or empty folder; `ConfigError` for
    another folder."""
    if not out.exists():
        return None
    if not out.is_dir():
        raise ConfigError(f"--out-scene {out} is a file: give the folder to write the rendered views to")
    if not any(out.iterdir()):
        return None
    try:
        marker = json.loads((out / "transforms.json").read_text()).get(MARKER)
    except (OSError, ValueError, AttributeError):
        marker = None
    if not isinstance(marker, dict):
        raise ConfigError(f"--out-scene {out} is a folder that `lego build` did not write for a bare PLY: "
                          "choose a new or empty folder for the rendered views")
    return marker


def write_field_scene(ply: str | Path, out: str | Path, *, cameras: str = "auto", n_views: int = 24,
                      size: tuple[int, int] = (640, 480), quiet: bool = False) -> FieldScene:
    """Write (or reuse) the scene folder `out` of the field `ply` (see the module docstring)."""
    import torch
    from PIL import Image

    from lego.render.preview import to_uint8
    from lego.render.rasterize import rasterize
    from lego.rundir import digest_files
    from lego.scene.cameras import viewmat_to_opengl_c2w
    from lego.scene.ply import read_ply
    from lego.scene.rig import rig_cameras

    ply, out = Path(ply), Path(out)
    old = _marker(out)
    gaussians = read_ply(ply)
    cams, how = rig_cameras(gaussians, cameras, n_views=n_views, size=size)
    spec = {"ply": str(ply.resolve()), "ply_digest": digest_files([ply]), "cameras": cameras,
            "views": len(cams), "size": list(size)}
    if old is not None and {k: old.get(k) for k in spec} == spec:
        return FieldScene(out, old.get("made", how), len(cams), True)
    if old is not None:
        shutil.rmtree(out / "images", ignore_errors=True)
    (out / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    from rich.console import Console
    from rich.progress import Progress

    with torch.no_grad(), Progress(disable=quiet, transient=True, console=Console(stderr=True)) as progress:
        task = progress.add_task("rendering the field's views", total=len(cams))
        for v, name in enumerate(cams.names):
            w, h = cams.size(v)
            r = rasterize(gaussians, cams.viewmats[v], cams.Ks[v], w, h)
            Image.fromarray(to_uint8(r.image.cpu().numpy())).save(out / "images" / f"{name}.png")
            K = cams.Ks[v].double()
            c2w = viewmat_to_opengl_c2w(cams.viewmats[v])
            frames.append({"file_path": f"images/{name}.png", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
                           "cx": float(K[0, 2]), "cy": float(K[1, 2]), "w": int(w), "h": int(h),
                           "transform_matrix": np.round(c2w.numpy(), 10).tolist()})
            progress.advance(task)
    transforms = {"camera_model": "PINHOLE", "ply_file_path": str(ply.resolve()),
                  MARKER: {**spec, "made": how}, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(transforms, indent=1))
    return FieldScene(out, how, len(cams), False)
