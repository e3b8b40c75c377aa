"""lego.viz answer pictures: the view that shows the answer with its context, drawn with a legend."""

from __future__ import annotations

import numpy as np
from PIL import Image

from lego.viz import answer_view, save_answer_picture
from lego_graph.model import Edge, Node, SceneGraph
from lego_graph.parsers import Chain
from lego_graph.query import query

D = 4


def _graph() -> SceneGraph:
    e = np.eye(D, dtype=np.float32)
    nodes = [Node(id=1, level=1, members=[0, 1], label="box", embeddings={"m": e[0]}),
             Node(id=2, level=1, members=[2], label="mug", embeddings={"m": e[1]})]
    return SceneGraph(nodes, [Edge(1, 2, "adj")])


def test_the_view_shows_most_of_the_nodes_then_the_least_visible_best():
    box, mug = np.array([0, 1]), np.array([2])
    close_up = np.full((10, 10), 2)  # the mug fills the view, the box is cut away
    both_small = np.full((10, 10), -1)
    both_small[0, :3], both_small[5, :2] = 0, 2
    both_large = np.full((10, 10), -1)
    both_large[:4], both_large[5:8] = 1, 2
    assert answer_view([box, mug], [close_up, both_small, both_large]) == 2
    assert answer_view([mug], [close_up, both_small, both_large]) == 0


def test_a_chain_answer_is_drawn_with_its_context_and_a_legend(tmp_path):
    g = _graph()
    e = np.eye(D, dtype=np.float32)
    res = query(g, e[:2], chain=Chain(("box", "mug"), ("adj",), ("on",)))
    fronts = [np.full((32, 32), 2), np.where(np.arange(32)[None, :] < 16, 0, 2).repeat(32, 0)]
    out = save_answer_picture(tmp_path / "a.png", g, res, lambda v: np.ones((32, 32, 3), np.float32), fronts,
                              ["close.png", "wide.png"])
    pixels = np.asarray(Image.open(out).convert("RGB")).reshape(-1, 3).astype(int)
    reddish = (pixels[:, 0] > 180) & (pixels[:, 1] < 120) & (pixels[:, 2] < 120)
    bluish = (pixels[:, 2] > 180) & (pixels[:, 0] < 120)
    assert reddish.sum() > 100 and bluish.sum() > 100  # the answer (mug) and its context (box) both shown
