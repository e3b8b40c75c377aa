"""The LERF-OVS evaluator on a scene whose answers are known: three flat squares of Gaussians facing
the camera, a hand-built graph over them (one level-2 part), and label files written in the LERF-OVS
schema whose polygons cover a square exactly, a quarter of it, or nothing of what the query finds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lego.eval.lerf import evaluate_lerf, lerf_masks, read_lerf_labels, segmentation_mask
from lego.errors import SceneError
from lego.render.field_scene import write_field_scene
from lego.scene.cameras import viewmat_to_opengl_c2w
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.scene.ply import write_ply
from lego_cli.lego import app
from lego_graph import store
from lego_graph.encoders import register_text_encoder, unregister_text_encoder
from lego_graph.model import Node, SceneGraph

F, W, H, DEPTH = 200.0, 240, 160, 4.0  # the camera: identity pose, looking along +z at the squares
# squares in pixels (x0, y0, x1, y1): A red, B blue, C green (small); the level-2 part is A's left half
SQUARES = {"A": (45, 55, 95, 105), "B": (145, 55, 195, 105), "C": (107.5, 10, 132.5, 35)}
AXES = {"red square": 0, "blue square": 1, "green square": 2, "left half": 3}


def _square(box, spacing: float = 0.02) -> torch.Tensor:
    (x0, y0, x1, y1) = [(v - c) * DEPTH / F for v, c in zip(box, (W / 2, H / 2, W / 2, H / 2))]
    xs = torch.arange(x0 + spacing / 2, x1, spacing)
    ys = torch.arange(y0 + spacing / 2, y1, spacing)
    gx, gy = torch.meshgrid(xs, ys, indexing="xy")
    return torch.stack([gx.reshape(-1), gy.reshape(-1), torch.full((gx.numel(),), DEPTH)], 1)


class AxisEncoder:
    model_id, dim = "axes", 4

    def encode(self, texts):
        out = np.zeros((len(texts), 4), np.float32)
        for i, t in enumerate(texts):
            out[i, AXES[t]] = 1.0
        return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerf")
    parts = {k: _square(b) for k, b in SQUARES.items()}
    means = torch.cat(list(parts.values()))
    n = len(means)
    colours = torch.cat([torch.tensor(c).expand(len(parts[k]), 3) for k, c in
                         zip(parts, [(0.9, 0.1, 0.1), (0.1, 0.1, 0.9), (0.1, 0.9, 0.1)])])
    field = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).clone(), torch.full((n, 3), 0.012),
                      torch.full((n,), 0.99), rgb_to_sh_dc(colours[:, None, :]))
    write_ply(root / "squares.ply", field)
    c2w = viewmat_to_opengl_c2w(torch.eye(4)).tolist()
    (root / "cams.json").write_text(json.dumps({"fl_x": F, "fl_y": F, "cx": W / 2, "cy": H / 2, "w": W, "h": H,
                                                "frames": [{"file_path": "images/frame_00001",
                                                            "transform_matrix": c2w}]}))
    write_field_scene(root / "squares.ply", root / "scene", cameras=str(root / "cams.json"), quiet=True)

    offsets = np.cumsum([0] + [len(p) for p in parts.values()])
    ids = {k: np.arange(offsets[i], offsets[i + 1], dtype=np.uint32) for i, k in enumerate(parts)}
    xs = means[:, 0].numpy()
    left = ids["A"][xs[ids["A"]] < xs[ids["A"]].mean()]

    def node(i, level, parent, members, axis):
        pts = means.numpy()[members]
        return Node(i, level, parent, centroid=pts.mean(0), radius=1.0, bbox_min=pts.min(0), bbox_max=pts.max(0),
                    members=members, embeddings={"axes": np.eye(4, dtype=np.float32)[axis]})

    graph = SceneGraph([node(1, 1, None, ids["A"], 0), node(2, 1, None, ids["B"], 1), node(3, 1, None, ids["C"], 2),
                        node(4, 2, 1, left, 3)])
    with store.open(root / "squares.db", create=True) as st:
        st.commit("scene", graph, "hand-built", {})
    register_text_encoder("axes", lambda arg: AxisEncoder())
    yield root, graph
    unregister_text_encoder("axes")


def _poly(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _labels(folder, objects) -> None:
    folder.mkdir(exist_ok=True)
    frame = {"info": {"name": "frame_00001.jpg", "width": W, "height": H},
             "objects": [{"category": c, "segmentation": _poly(*b), "bbox": list(b)} for c, b in objects]}
    (folder / "frame_00001.json").write_text(json.dumps(frame))


def test_known_answers(world, tmp_path):
    root, graph = world
    ax0, ay0, ax1, ay1 = SQUARES["A"]
    bx0, by0, bx1, by1 = SQUARES["B"]
    _labels(tmp_path / "labels", [
        ("red square", (ax0, ay0, (ax0 + ax1) / 2, ay1)),  # two polygons of one category: their union is A
        ("red square", ((ax0 + ax1) / 2, ay0, ax1, ay1)),
        ("left half", (ax0, ay0, (ax0 + ax1) / 2, ay1)),  # the level-2 part: the level of S_max is 2
        ("blue square", (bx0 + 12.5, by0 + 12.5, bx1 - 12.5, by1 - 12.5)),  # B's central quarter
        ("green square", (5, 120, 40, 150)),  # empty floor: the matched C is elsewhere
    ])
    report = evaluate_lerf(graph, root / "scene", tmp_path / "labels")
    by = {r["category"]: r for r in report["results"]}
    assert report["frames"] == 1 and report["queries"] == 4 and report["levels"] == [1, 2]
    assert by["red square"]["iou"] > 0.9 and by["red square"]["level"] == 1 and by["red square"]["nodes"] == [1]
    assert by["left half"]["iou"] > 0.85 and by["left half"]["level"] == 2 and by["left half"]["nodes"] == [4]
    assert by["blue square"]["iou"] == pytest.approx(26 * 26 / (50 * 50), abs=0.02)  # polygons fill their outline
    assert by["green square"]["iou"] == 0.0 and by["green square"]["nodes"] == [3]
    assert [by[c]["hit"] for c in ("red square", "left half", "blue square", "green square")] == [True] * 3 + [False]
    assert report["mIoU"] == pytest.approx(np.mean([r["iou"] for r in report["results"]]))
    assert report["mIoU"] == pytest.approx((1 + 1 + 0.27 + 0) / 4, abs=0.05)
    assert report["localization_accuracy"] == 0.75


def test_the_cli_scores_a_committed_graph(world, tmp_path):
    root, _ = world
    _labels(tmp_path / "labels", [("blue square", SQUARES["B"])])
    r = CliRunner().invoke(app, ["eval", "lerf", str(root / "scene"), "--labels", str(tmp_path / "labels"), "--db",
                                 str(root / "squares.db"), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["graph"] == {"db": str(root / "squares.db"), "scene": "scene", "version": 1}
    assert out["mIoU"] > 0.9 and out["localization_accuracy"] == 1.0
    r = CliRunner().invoke(app, ["eval", "lerf", str(root / "scene"), "--labels", str(tmp_path / "labels"), "--db",
                                 str(root / "squares.db")])
    assert r.exit_code == 0 and "mIoU" in r.stdout and "blue square" in r.stdout, r.output


def test_label_files_are_read_in_the_lerf_schema(tmp_path):
    _labels(tmp_path / "l", [("mug", (10, 10, 19, 14)), ("mug", (30, 30, 31, 33))])
    (frame,) = read_lerf_labels(tmp_path / "l")
    assert frame.name == "frame_00001.jpg" and frame.categories == ["mug"]
    mask, boxes = lerf_masks(frame)["mug"]
    assert mask.shape == (H, W) and mask.sum() == 10 * 5 + 2 * 4 and boxes.shape == (2, 4)
    bad = json.loads((tmp_path / "l" / "frame_00001.json").read_text())
    del bad["objects"][0]["segmentation"]
    (tmp_path / "l" / "frame_00001.json").write_text(json.dumps(bad))
    with pytest.raises(SceneError, match=r"objects\[0\]\.segmentation must be a polygon"):
        read_lerf_labels(tmp_path / "l")
    with pytest.raises(SceneError, match="hold no .json label file"):
        read_lerf_labels(tmp_path)


def test_a_frame_that_is_no_view_is_named(world, tmp_path):
    root, graph = world
    _labels(tmp_path / "labels", [("red square", SQUARES["A"])])
    frame = json.loads((tmp_path / "labels" / "frame_00001.json").read_text())
    frame["info"]["name"] = "frame_00099.jpg"
    (tmp_path / "labels" / "frame_00001.json").write_text(json.dumps(frame))
    with pytest.raises(SceneError, match="frame 'frame_00099.jpg' is no view"):
        evaluate_lerf(graph, root / "scene", tmp_path / "labels")


def test_the_mask_chain_keeps_a_clean_region_and_drops_a_faint_one():
    rendered = np.zeros((120, 160))
    rendered[10:70, 10:90] = 1.0
    rendered[100:110, 140:150] = 0.2  # a faint region: below the threshold after min-max normalisation
    mask = segmentation_mask(rendered)
    truth = rendered == 1.0
    assert np.logical_and(mask, truth).sum() / np.logical_or(mask, truth).sum() > 0.95  # corners round off
    assert mask[truth].mean() > 0.95 and not mask[100:110, 140:150].any() and not mask[~truth].any()
