"""Scene graphs as files: the versioned ``lego-graph`` JSON format (read and write), networkx
node-link JSON and GraphML (write only).

The ``lego-graph`` format, version 1 (JSON Schema: ``lego_graph/schema/graph-v1.json``, `schema()`)::

    {"format": "lego-graph", "version": 1,
     "scene": "kitchen",                   # null for a graph not taken from a database
     "message": "...", "params": {...},    # the version's message and build parameters
     "attrs": {...},                       # free graph attributes
     "embedding_models": {"clip": 512},    # model id -> dimension
     "nodes": [{"id": 4, "level": 2, "parent": 1, "children": [9, 12],
                "centroid": [x, y, z], "radius": r, "bbox": {"min": [...], "max": [...]},
                "n_gaussians": 812,
                "label": "handle", "caption": "...", "score": 0.31,   # only when present
                "best_views": [{"view": 3, "score": 0.12, "name": "frame_003.png"}],
                "attrs": {...},                                       # only when not empty
                "embeddings": {"clip": "<base64 float32 LE>"},        # only with embeddings
                "members": "<base64 uint32 LE, sorted>",              # only with members
                "member_confidence": "<base64 float32 LE>"}, ...],    # beside members, when one is < 1
     "edges": {"hier": [[parent, child], ...], "adj": [[a, b], ...],  # [a, b, {attrs}] when it has some
               "rel": [[src, dst, {"type": "on"}], ...]}}             # only when the graph has rel edges

``member_confidence`` holds, in the order of ``members``, each membership's confidence in [0, 1]
(`lego.segment.assign_rest`: 1 for the Gaussians the tree clustered); a node without it has every
member at 1, as in files written before it existed.

The file is canonical: keys in the order above (free ``attrs``/``params`` objects with sorted keys),
nodes by id, edges sorted, floats written as the shortest repr of their float64 value, compact
separators, UTF-8, one trailing newline; so ``export -> import -> export`` is byte-identical.
Database bookkeeping (version id, parent, creation time, tags) is not part of the file, which is a
portable snapshot: it changes when the file is imported elsewhere. Import (`from_json`) checks the
header, the schema and then every model invariant, and raises `FormatError` naming the offending
field or node; nothing is returned (and so nothing is written) for a bad file.

GraphML holds only scalar attributes: vectors are flattened (``centroid_x`` ...), lists and objects
(children, best_views, attrs, edge attributes) are JSON-encoded strings, embeddings and members
base64 strings as above, absent values (no label) are left out, and characters XML 1.0 cannot hold
(control characters in a label) become U+FFFD; the graph attribute ``lego_graph_encoding`` says so
in the file.
"""

from __future__ import annotations

import base64
import binascii
import errno
import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from lego_graph.errors import FormatError, GraphValidationError, NodeNotFound
from lego_graph.model import EDGE_KINDS, Edge, Node, SceneGraph

__all__ = ["FORMAT", "FORMAT_VERSION", "EXPORT_FORMATS", "GraphDocument", "schema", "node_records", "node_detail", "to_json", "from_json",
           "read_json", "to_node_link", "to_graphml", "render", "write_atomic"]

FORMAT = "lego-graph"
FORMAT_VERSION = 1
EXPORT_FORMATS = ("json", "node-link", "graphml")
GRAPHML_NOTE = ("lists and objects (children, best_views, attrs, edge attrs) are JSON strings; centroid and bbox "
                "are flattened to _x/_y/_z; embeddings (embedding:<model>), members and member_confidence are base64 "
                "of little-endian float32 / uint32 / float32; absent values are omitted; characters XML cannot hold are replaced by U+FFFD")
_XML_INVALID = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff\ud800-\udfff]")


@dataclass
class GraphDocument:
    """A graph read from a file, with the version metadata it carried."""

    graph: SceneGraph
    scene: str | None = None
    message: str = ""
    params: dict[str, Any] = field(default_factory=dict)


@lru_cache(maxsize=1)
def _schema_text() -> str:
    return resources.files("lego_graph").joinpath("schema", f"graph-v{FORMAT_VERSION}.json").read_text("utf-8")


def schema() -> dict[str, Any]:
    """The JSON Schema of the current format version (shipped as package data)."""
    return json.loads(_schema_text())


def _inline(node: Any, defs: dict) -> Any:
    """`node` with every local ``{"$ref": "#/$defs/x"}`` replaced by the definition itself."""
    if isinstance(node, dict):
        if "$ref" in node:
            return _inline(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


@lru_cache(maxsize=1)
def _validator():
    """A validator of the schema with its references inlined: the same rules, validated about twice
    as fast (reference lookups dominate jsonschema's time on large files)."""
    import jsonschema

    full = schema()
    return jsonschema.Draft202012Validator(_inline(full, full["$defs"]))


def _canonical(value: Any) -> Any:
    """Free JSON data with object keys sorted (recursively)."""
    if isinstance(value, dict):
        return {str(k): _canonical(value[k]) for k in sorted(value, key=str)}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def _dumps(doc: Any) -> str:
    return json.dumps(doc, ensure_ascii=False, allow_nan=False, separators=(",", ":")) + "\n"


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def _edge_list(graph: SceneGraph, kind: str, pairs: np.ndarray) -> list[list]:
    out = []
    for src, dst in pairs.tolist():
        attrs = graph.edge_attrs(src, dst, kind)
        out.append([src, dst, _canonical(dict(attrs))] if attrs else [src, dst])
    return out


def node_records(graph: SceneGraph, ids=None, *, with_embeddings: bool = False,
                 with_members: bool = False) -> list[dict[str, Any]]:
    """The format's node objects of the nodes `ids` (all, in id order, when None)."""
    t = graph.table
    rows = np.arange(len(t.ids)) if ids is None else graph.rows(np.asarray(ids, np.int64).reshape(-1))
    ids, level, parent = t.ids[rows].tolist(), t.level[rows].tolist(), t.parent[rows].tolist()
    centroid, radius = t.centroid[rows].tolist(), t.radius[rows].tolist()
    bmin, bmax, ng = t.bbox_min[rows].tolist(), t.bbox_max[rows].tolist(), t.n_gaussians[rows].tolist()
    score = t.score[rows].tolist()
    m_off, v_off = t.member_offsets, t.view_offsets
    view_ids, view_scores = t.view_ids.tolist(), t.view_scores.tolist()
    emb_rows: dict[str, dict[int, int]] = {}
    if with_embeddings:
        emb_rows = {m: {int(i): k for k, i in enumerate(eids)} for m, (eids, _) in sorted(t.embeddings.items())}
    child_lists: dict[int, list[int]] = {}
    if len(rows) < len(t.ids):  # a few nodes: their own children, not a pass over every node
        child_lists = {i: list(graph.node(i).children) for i in ids}
    else:
        kids = t.parent >= 0
        for p, c in zip(t.parent[kids].tolist(), t.ids[kids].tolist()):
            child_lists.setdefault(p, []).append(c)
    records = []
    for k, r in enumerate(rows.tolist()):
        node: dict[str, Any] = {
            "id": ids[k], "level": level[k], "parent": None if parent[k] < 0 else parent[k],
            "children": sorted(child_lists.get(ids[k], [])), "centroid": centroid[k], "radius": radius[k],
            "bbox": {"min": bmin[k], "max": bmax[k]}, "n_gaussians": ng[k],
        }
        if t.label[r] is not None:
            node["label"] = t.label[r]
        if t.caption[r] is not None:
            node["caption"] = t.caption[r]
        if score[k] == score[k]:  # not NaN
            node["score"] = score[k]
        node["best_views"] = [{"view": view_ids[j], "score": view_scores[j], "name": t.view_names[j]}
                              for j in range(v_off[r], v_off[r + 1])]
        if t.attrs[r]:
            node["attrs"] = _canonical(dict(t.attrs[r]))
        emb = {m: _b64(t.embeddings[m][1][at[ids[k]]], "<f4") for m, at in emb_rows.items() if ids[k] in at}
        if emb:
            node["embeddings"] = emb
        if with_members and m_off[r + 1] > m_off[r]:
            node["members"] = _b64(t.members[m_off[r]:m_off[r + 1]], "<u4")
            conf = t.member_confidence[m_off[r]:m_off[r + 1]]
            if (conf < 1).any():
                node["member_confidence"] = _b64(conf, "<f4")
        records.append(node)
    return records


def node_detail(graph: SceneGraph, node: int, where: str = "the graph") -> dict[str, Any]:
    """One node's record (`node_records`) with its adjacent nodes, ancestors and embedding models;
    `NodeNotFound` naming `where` and the graph's id range when it has no such node."""
    if node not in graph:
        span = f"{int(graph.ids.min())}..{int(graph.ids.max())}" if len(graph) else "-"
        raise NodeNotFound(f"{where} has no node {node} ({len(graph)} nodes; ids {span})")
    record = node_records(graph, [node])[0]
    record["adj"] = list(graph.neighbours(node, "adj"))
    record["ancestors"] = graph.ancestors(node)
    record["embedding_models"] = sorted(graph.node(node).embeddings)
    return record


def to_json(graph: SceneGraph, *, scene: str | None = None, message: str = "", params: dict | None = None,
            with_embeddings: bool = False, with_members: bool = False) -> str:
    """The graph in the canonical ``lego-graph`` JSON format (see the module docstring)."""
    t = graph.table
    kids = t.parent >= 0
    nodes = node_records(graph, with_embeddings=with_embeddings, with_members=with_members)
    doc = {
        "format": FORMAT, "version": FORMAT_VERSION, "scene": scene, "message": message,
        "params": _canonical(dict(params or {})), "attrs": _canonical(dict(graph.attrs)),
        "embedding_models": {m: int(d) for m, d in sorted(graph.embedding_dims.items())},
        "nodes": nodes,
        "edges": {"hier": _edge_list(graph, "hier", np.stack([t.parent[kids], t.ids[kids]], 1)),
                  "adj": _edge_list(graph, "adj", graph.adjacency())},
    }
    rel_ids, rel_types = graph.relations()
    if len(rel_types):
        doc["edges"]["rel"] = [[a, b, _canonical({**dict(graph.edge_attrs(a, b, "rel")), "type": ty})]
                               for (a, b), ty in zip(rel_ids.tolist(), rel_types)]
    try:
        return _dumps(doc)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"the graph cannot be written as JSON (attrs or params must be JSON data): {exc}") from None


# -- import -------------------------------------------------------------------------------------------
def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise FormatError(f"duplicate key {key!r} in a JSON object")
        out[key] = value
    return out


def _no_constants(name: str) -> Any:
    raise FormatError(f"{name} is not valid JSON (numbers must be finite)")


def _where(doc: Any, path: list) -> str:
    """A JSON path as text, naming the node id when inside ``nodes[i]``."""
    out = ""
    for k, part in enumerate(path):
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
        if k == 1 and path[0] == "nodes" and isinstance(part, int):
            try:
                out += f" (node {doc['nodes'][part]['id']})"
            except (KeyError, TypeError, IndexError):
                pass
    return out or "the document"


def _decode(text: str, dtype: str, where: str) -> np.ndarray:
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise FormatError(f"{where} is not valid base64") from None
    if len(raw) % 4:
        raise FormatError(f"{where} holds {len(raw)} bytes, not a whole number of 4-byte values")
    return np.frombuffer(raw, dtype=dtype)


def from_json(text: str | bytes, *, source: str = "the JSON document") -> GraphDocument:
    """Read and fully validate a ``lego-graph`` document; `FormatError` (naming `source` and the
    offending field or node) for anything malformed, schema-violating or inconsistent."""
    import jsonschema

    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FormatError(f"{source} is not UTF-8 text ({exc})") from None
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constants)
    except json.JSONDecodeError as exc:
        raise FormatError(f"{source} is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except FormatError as exc:
        raise FormatError(f"{source}: {exc}") from None
    except (ValueError, RecursionError) as exc:  # an integer of over 4,300 digits; arrays nested too deeply
        raise FormatError(f"{source} cannot be read as JSON data ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise FormatError(f"{source} is not a lego-graph file (its \"format\" must be {FORMAT!r})")
    if doc.get("version") != FORMAT_VERSION:
        version = doc.get("version")
        hint = "written by a newer lego_graph: upgrade to read it" if isinstance(version, int) and version > FORMAT_VERSION else ""
        raise FormatError(f"{source} has format version {version!r}; this lego_graph reads version {FORMAT_VERSION}"
                          + (f" ({hint})" if hint else ""))
    error = jsonschema.exceptions.best_match(_validator().iter_errors(doc))
    if error is not None:
        raise FormatError(f"{source}: {_where(doc, list(error.absolute_path))}: {error.message}")
    try:
        graph = _graph(doc)
    except (GraphValidationError, FormatError) as exc:
        raise FormatError(f"{source}: {exc}") from None
    except OverflowError as exc:  # an id, level or coordinate beyond int64 / float64
        raise FormatError(f"{source}: a number is out of range ({exc}); ids and levels must fit in 64-bit "
                          "integers and coordinates in 64-bit floats") from None
    return GraphDocument(graph=graph, scene=doc["scene"], message=doc["message"], params=doc["params"])


def _graph(doc: dict) -> SceneGraph:
    dims = doc["embedding_models"]
    nodes = []
    for raw in doc["nodes"]:
        where = f"node {raw['id']}"
        embeddings = {}
        for model, text in raw.get("embeddings", {}).items():
            if model not in dims:
                raise FormatError(f"{where}: embedding model {model!r} is not listed in embedding_models")
            vec = _decode(text, "<f4", f"{where}: embedding {model!r}")
            if len(vec) != dims[model]:
                raise FormatError(f"{where}: embedding {model!r} has {len(vec)} values, but embedding_models "
                                  f"gives {dims[model]} dimensions")
            embeddings[model] = vec
        members = _decode(raw["members"], "<u4", f"{where}: members") if "members" in raw else np.zeros(0, np.uint32)
        confidence = None
        if "member_confidence" in raw:
            confidence = _decode(raw["member_confidence"], "<f4", f"{where}: member_confidence")
            if len(confidence) != len(members):
                raise FormatError(f"{where}: member_confidence has {len(confidence)} values for {len(members)} members")
        nodes.append(Node(
            id=raw["id"], level=raw["level"], parent=raw["parent"], centroid=raw["centroid"], radius=raw["radius"],
            bbox_min=raw["bbox"]["min"], bbox_max=raw["bbox"]["max"], n_gaussians=raw["n_gaussians"],
            members=members, member_confidence=confidence, embeddings=embeddings,
            best_views=tuple((v["view"], v["score"], v["name"]) for v in raw["best_views"]),
            label=raw.get("label"), caption=raw.get("caption"), score=raw.get("score"), attrs=raw.get("attrs", {}),
            children=tuple(raw["children"]),
        ))
    edges = [Edge(e[0], e[1], kind, e[2] if len(e) > 2 else {}) for kind in ("hier", "adj") for e in doc["edges"][kind]]
    edges += [Edge(e[0], e[1], "rel", {k: v for k, v in e[2].items() if k != "type"}, e[2]["type"])
              for e in doc["edges"].get("rel", ())]
    graph = SceneGraph(nodes, edges, embedding_dims=dims, attrs=doc["attrs"])
    for raw in doc["nodes"]:  # the format requires every node's children, so an empty list is checked too
        if not raw["children"] and graph.node(raw["id"]).children:
            raise FormatError(f"node {raw['id']}: children [] disagree with the parents of the other nodes, which "
                              f"give {list(graph.node(raw['id']).children)}: list them, or fix those parents")
    n_hier = int((graph.table.parent >= 0).sum())
    listed = {(e[0], e[1]) for e in doc["edges"]["hier"]}
    if len(listed) != n_hier:
        raise FormatError(f"edges.hier lists {len(listed)} distinct edges, but the nodes' parents give {n_hier}: "
                          "every parent -> child pair must be listed once")
    return graph


def read_json(path: str | Path) -> GraphDocument:
    """`from_json` of a file (missing or unreadable file -> `FormatError`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(f"cannot read {path}: {exc.strerror}") from None
    return from_json(data, source=str(path))


# -- other formats -------------------------------------------------------------------------------------
def _networkx(graph: SceneGraph, with_embeddings: bool, with_members: bool):
    g = graph.to_networkx()
    for _, data in g.nodes(data=True):
        if not with_embeddings:
            del data["embeddings"]
        if not with_members:
            del data["members"], data["member_confidence"]
    return g


def to_node_link(graph: SceneGraph, *, with_embeddings: bool = False, with_members: bool = False) -> str:
    """networkx node-link JSON of `SceneGraph.to_networkx` (embeddings and members as float / int lists
    when asked for, left out otherwise)."""
    import networkx as nx

    data = nx.node_link_data(_networkx(graph, with_embeddings, with_members), edges="edges")
    return json.dumps(_canonical(data), ensure_ascii=False, allow_nan=False) + "\n"


def to_graphml(graph: SceneGraph, *, with_embeddings: bool = False, with_members: bool = False) -> str:
    """GraphML (see the module docstring for how non-scalar attributes are encoded)."""
    import networkx as nx

    t = graph.table
    g = nx.DiGraph(attrs=json.dumps(_canonical(dict(graph.attrs))),
                   embedding_dims=json.dumps(dict(sorted(graph.embedding_dims.items()))),
                   lego_graph_encoding=GRAPHML_NOTE)
    emb_rows = {m: {int(i): k for k, i in enumerate(eids)} for m, (eids, _) in t.embeddings.items()}
    for node in graph:
        data: dict[str, Any] = {"level": node.level, "radius": node.radius, "n_gaussians": node.n_gaussians,
                                "children": json.dumps(list(node.children)),
                                "best_views": json.dumps([[v.view, v.score, v.name] for v in node.best_views]),
                                "attrs": json.dumps(_canonical(dict(node.attrs)))}
        if node.parent is not None:
            data["parent"] = node.parent
        for name in ("centroid", "bbox_min", "bbox_max"):
            for axis, value in zip("xyz", getattr(node, name).tolist()):
                data[f"{name}_{axis}"] = value
        for name in ("label", "caption"):
            if getattr(node, name) is not None:
                data[name] = _XML_INVALID.sub("\ufffd", getattr(node, name))
        if node.score is not None:
            data["score"] = node.score
        if with_embeddings:
            for model, rows in emb_rows.items():
                if node.id in rows:
                    data[f"embedding:{model}"] = _b64(t.embeddings[model][1][rows[node.id]], "<f4")
        if with_members and len(node.members):
            data["members"] = _b64(node.members, "<u4")
            if (node.member_confidence < 1).any():
                data["member_confidence"] = _b64(node.member_confidence, "<f4")
        g.add_node(node.id, **data)
    for e in graph.edges:
        if e.kind != "rel":
            g.add_edge(e.src, e.dst, kind=e.kind, attrs=json.dumps(_canonical(dict(e.attrs))))
    g.graph["rel"] = json.dumps(graph.to_networkx().graph["rel"]) if graph.relations()[1] else "[]"
    return "\n".join(nx.generate_graphml(g)) + "\n"


def render(graph: SceneGraph, fmt: str = "json", *, scene: str | None = None, message: str = "",
           params: dict | None = None, with_embeddings: bool = False, with_members: bool = False) -> str:
    """The graph as text in one of `EXPORT_FORMATS` (the version metadata goes only into ``json``)."""
    if fmt == "json":
        return to_json(graph, scene=scene, message=message, params=params,
                       with_embeddings=with_embeddings, with_members=with_members)
    if fmt == "node-link":
        return to_node_link(graph, with_embeddings=with_embeddings, with_members=with_members)
    if fmt == "graphml":
        return to_graphml(graph, with_embeddings=with_embeddings, with_members=with_members)
    raise FormatError(f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")


def write_atomic(path: str | Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` through a temporary file in the same folder, so a failure
    leaves no partial file and an existing file is replaced only when the new one is complete."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(errno.ENOENT, "the folder to write into does not exist", str(path.parent))
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the file to write", str(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except PermissionError:
        raise PermissionError(errno.EACCES, "no permission to write into the folder", str(path.parent)) from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the permissions open() would
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
