"""A model id read from a database resolves only by name under $LEGO_MODELS, never as a path: a graph
whose model id names a folder cannot make a query open it (a real tiny CLIP folder, a real database)."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from fixtures.tiny_clip import tiny_clip_dir  # noqa: F401 (fixture)
from lego_cli.lego_query import app
from lego_graph import store
from lego_graph.model import Node, SceneGraph


def _db_with_model(path, model_id: str, dim: int = 16):
    rng = np.random.default_rng(0)
    nodes = [Node(k, 1, embeddings={model_id: rng.normal(size=dim).astype(np.float32)}) for k in range(3)]
    with store.open(path, create=True) as database:
        database.commit("s", SceneGraph(nodes, embedding_dims={model_id: dim}))


def test_a_model_id_naming_a_folder_is_not_opened(tmp_path, tiny_clip_dir, monkeypatch):
    monkeypatch.setenv("LEGO_MODELS", str(tiny_clip_dir.parent))
    by_path, by_name = tmp_path / "path.db", tmp_path / "name.db"
    _db_with_model(by_path, f"clip-onnx:{tiny_clip_dir}")
    _db_with_model(by_name, "clip-onnx:tiny-clip")
    result = CliRunner().invoke(app, ["query", str(by_path), "a mug"])
    assert result.exit_code == 2 and result.stderr.startswith("Error: ")
    assert "resolves only by name under $LEGO_MODELS (never as a path)" in result.stderr
    result = CliRunner().invoke(app, ["query", str(by_name), "a mug", "--json"])
    # the same model, found by its name: an answer, or an explicit no-match (exit 1) on random embeddings
    assert result.exit_code in (0, 1) and "Error" not in result.stderr, result.stderr
    assert json.loads(result.stdout)["query"] == "a mug"
