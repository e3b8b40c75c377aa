"""`lego synth` scene directories: they load through the scene loader, and the ground truth reads back."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.synthetic.io import load_ground_truth, load_masks
from lego.synthetic.sensors import SamModel, SamNoise, mask_statistics, simulate_sam
from lego.synthetic.world import generate


def test_synth_output_loads_through_the_scene_loader(tiny_scene):
    from lego.scene.loaders import load_scene

    out, summary = tiny_scene
    record = load_scene(out)
    world = generate("tiny", 0)
    assert record.format == "lego-synth" and len(record) == summary["n_views"] == len(world.cameras)
    assert torch.allclose(record.cameras.viewmats, world.cameras.viewmats, atol=1e-5)  # OpenGL c2w round trip
    assert torch.allclose(record.cameras.Ks, world.cameras.Ks)
    assert record.image(0).shape == (48, 48, 3)
    assert record.gaussians is not None and len(record.gaussians) == summary["n_gaussians"] == len(world.gaussians)
    assert torch.allclose(record.gaussians.means, world.gaussians.means)
    assert record.masks_dir == out / "masks" and record.depth_paths is not None
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # mkdir's permissions, not mkdtemp's 0700
    assert record.background == pytest.approx(world.preset.background)
    depth = np.load(record.depth_paths[0], allow_pickle=False)
    assert depth.shape == (48, 48) and depth.max() > 0


def test_ground_truth_reads_back(tiny_scene):
    out, summary = tiny_scene
    truth = load_ground_truth(out)
    world = generate("tiny", 0)
    assert truth.nodes == world.truth.nodes and truth.relations == world.truth.relations
    assert np.array_equal(truth.gaussians_at(3), world.truth.gaussians_at(3))
    assert truth.meta["preset"] == "tiny" and len(truth.meta["camera_kinds"]) == len(truth.view_names)
    meta = json.loads((out / "gt.json").read_text())
    assert meta["format"] == "lego-synth-gt/1" and {"id", "label", "depth", "parent", "template"} <= set(meta["nodes"][1])
    maps = truth.view_maps(0)
    assert maps.shape == (truth.max_depth + 1, 48, 48) and maps.min() == -1
    fg = maps[0] >= 0
    for d in range(1, truth.max_depth + 1):  # nested: every pixel's node at d is under its node at d - 1
        assert np.array_equal(truth.path[maps[d][fg], d - 1], maps[d - 1][fg])
    # the masks are the simulated SAM's at the recorded profile, on the written images
    masks = load_masks(out)
    assert len(masks) == len(truth.view_names) and sum(len(m) for m in masks) == summary["n_masks"]
    assert meta["sam_profile"] == summary["sam_profile"] == "realistic" and meta["sam"]["noise"]["thin_px"] > 0
    images = [np.asarray(Image.open(out / "images" / f"{n}.png"), np.float32)[..., :3] / 255 for n in truth.view_names]
    again = simulate_sam(truth, 0, SamModel(noise=SamNoise.profile("realistic")), images=images)
    assert all(np.array_equal(a.masks, b.masks) and np.array_equal(a.granularity, b.granularity)
               and np.allclose(a.scores, b.scores) for a, b in zip(masks, again))
    assert summary["mask_statistics"] == mask_statistics(masks, truth).to_json()
    for path in out.rglob("*.npz"):  # nothing is pickled
        np.load(path, allow_pickle=False).close()
    c = Contributions.load(out / "contributions" / "view_0000.npz")
    assert c.shape == (48, 48) and c.top_k == 16


def test_ground_truth_matches_downscaled_loads(tiny_scene):
    from lego.scene.loaders import load_scene

    out, _ = tiny_scene
    record = load_scene(out, downscale=3)
    small = load_ground_truth(out, downscale=3)
    full = load_ground_truth(out).view_maps(1)
    assert small.view_maps(1).shape[1:] == (record.cameras.size(1)[1], record.cameras.size(1)[0]) == (16, 16)
    assert np.array_equal(small.view_maps(1), full[:, 1::3, 1::3])


def test_contact_sheet_is_written(tiny_scene):
    from PIL import Image

    out, _ = tiny_scene
    with Image.open(out / "contact_sheet.png") as im:
        assert im.width > 1000 and im.height > 400


def test_synth_refuses_a_non_empty_directory_and_writes_nothing(tmp_path):
    from lego_cli.lego import app

    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = CliRunner().invoke(app, ["synth", "--preset", "tiny", "--out", str(out)])
    assert result.exit_code == 2 and "Error:" in result.output and "not empty" in result.output
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no temporary directory left behind
    bad = CliRunner().invoke(app, ["synth", "--preset", "castle", "--out", str(tmp_path / "other")])
    assert bad.exit_code == 2 and "unknown synthetic preset" in bad.output
    assert not (tmp_path / "other").exists()
    for flag, message in (("--sam-profile", "unknown SAM profile 'noisy'"), ("--encoder-profile", "unknown encoder profile")):
        bad = CliRunner().invoke(app, ["synth", "--preset", "tiny", flag, "noisy", "--out", str(tmp_path / "other")])
        assert bad.exit_code == 2 and message in bad.output and "Traceback" not in bad.output
        assert not (tmp_path / "other").exists()
    bad = CliRunner().invoke(app, ["synth", "--preset", "tiny", "--backend", "vulkan", "--out", str(tmp_path / "other")])
    assert bad.exit_code == 2 and "unknown rasterizer backend 'vulkan'" in bad.output and "[synth]" not in bad.output
    assert not (tmp_path / "other").exists()


def test_maskset_files_match_the_contract(tiny_scene):
    out, _ = tiny_scene
    ms = MaskSet.load(out / "masks" / "view_0000.npz")
    assert ms.shape == (48, 48) and set(np.unique(ms.granularity).tolist()) <= {0, 1, 2}
    assert ((ms.scores >= 0) & (ms.scores <= 1)).all()
