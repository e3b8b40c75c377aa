"""lego_graph: a versioned database of hierarchical, language-grounded 3D scene graphs, and its
query engine. Never imports torch.

The public names below are loaded on first use (PEP 562), so ``import lego_graph.errors`` (which
every CLI does at start-up) does not pay for FAISS and SQLite.

- model: `Node`, `ViewRef`, `Edge`, `NodeTable`, `SceneGraph`, `EDGE_KINDS`
- store: `Store`, `Version`, `Deleted`, `open_store` (= ``lego_graph.store.open``)
- index: `NodeIndex`, `IndexParams`
- diff: `GraphDiff`, `diff_graphs`
- export: `GraphDocument`, `to_json`, `from_json`, `read_json`
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "EDGE_KINDS": ("lego_graph.model", "EDGE_KINDS"),
    "Node": ("lego_graph.model", "Node"),
    "ViewRef": ("lego_graph.model", "ViewRef"),
    "Edge": ("lego_graph.model", "Edge"),
    "NodeTable": ("lego_graph.model", "NodeTable"),
    "SceneGraph": ("lego_graph.model", "SceneGraph"),
    "Store": ("lego_graph.store", "Store"),
    "Version": ("lego_graph.store", "Version"),
    "Deleted": ("lego_graph.store", "Deleted"),
    "open_store": ("lego_graph.store", "open"),
    "NodeIndex": ("lego_graph.index", "NodeIndex"),
    "IndexParams": ("lego_graph.index", "IndexParams"),
    "GraphDiff": ("lego_graph.diff", "GraphDiff"),
    "diff_graphs": ("lego_graph.diff", "diff_graphs"),
    "GraphDocument": ("lego_graph.export", "GraphDocument"),
    "to_json": ("lego_graph.export", "to_json"),
    "from_json": ("lego_graph.export", "from_json"),
    "read_json": ("lego_graph.export", "read_json"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'lego_graph' has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
