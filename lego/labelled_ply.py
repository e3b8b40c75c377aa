"""A Gaussian field labelled with its scene graph's segments, as a PLY that splat viewers open.

`label_field` adds, for every level k of the graph (1 = coarsest), five plain vertex properties
to each Gaussian: ``lego_segment_k`` (int, the graph node holding it at level k, or the deepest
one above where its branch ends; -1 when no node holds it), ``lego_confidence_k`` (float in [0,
1], that membership's confidence, `lego.segment.assign_rest`), and ``lego_red_k``, ``lego_green_k``,
``lego_blue_k`` (float in 0..1: the node's colour, `lego.viz.node_colors`, the colours of the
segment PNGs). Viewers that do not know them (SuperSplat, the INRIA viewers) keep them as they are.
With ``colour_by_level=K``, the splats' own colour becomes the level-K node colour (``f_dc`` set
from it, ``f_rest`` zeroed so the colour is the same from every side); by default they keep theirs.
`segment_field` selects one node's Gaussians, every member (the hidden ones inside included).

The members are indexes into the field the graph was built from, so the field must be that one:
`field_path` finds it in the version's build parameters, and `check_field` refuses a field whose
size differs from the graph's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from lego.errors import ConfigError, PlyError
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc

__all__ = ["PROPERTY_PREFIX", "level_labels", "field_path", "check_options", "check_field", "label_field",
           "segment_field"]

PROPERTY_PREFIX = "lego_"


def level_labels(graph, n_gaussians: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """``(levels, ids [L, N] int64, confidence [L, N] float32)``: per level of `graph`, each Gaussian's
    node at that level or the deepest above it (-1 and confidence 0 where no node holds it). Members
    beyond `n_gaussians` are left out (`check_field` refuses such a field first)."""
    t = graph.table
    levels = graph.levels
    ids = np.full((len(levels), n_gaussians), -1, np.int64)
    conf = np.zeros((len(levels), n_gaussians), np.float32)
    for row in np.argsort(t.level, kind="stable"):
        lo, hi = t.member_offsets[row], t.member_offsets[row + 1]
        members = np.asarray(t.members[lo:hi], np.int64)
        inside = members < n_gaussians
        for j, level in enumerate(levels):
            if t.level[row] <= level:
                ids[j, members[inside]] = t.ids[row]
                conf[j, members[inside]] = t.member_confidence[lo:hi][inside]
    return levels, ids, conf


def field_path(params: Mapping[str, Any], gaussians: str | Path | None, what: str) -> Path:
    """The field PLY of a version: `gaussians` when given, else the one its build parameters name
    (``gaussians``, or the build's ``--gaussians``); `ConfigError` when none is known or it is missing."""
    if gaussians is None:
        build = params.get("build") if isinstance(params.get("build"), Mapping) else {}
        gaussians = params.get("gaussians") or build.get("gaussians")
        if not gaussians:
            raise ConfigError(f"{what} does not record the Gaussian field it was built from: pass --gaussians PLY")
        source = f"the field {what} was built from"
    else:
        source = "--gaussians"
    path = Path(gaussians)
    if not path.is_file():
        raise ConfigError(f"{source}, {path}, is not a file: pass --gaussians PLY with the field the graph was built from")
    return path


def check_options(graph, node: int | None = None, colour_by_level: int | None = None) -> None:
    """Refuse a node `graph` does not have, or a colouring level it does not have."""
    if node is not None and node not in graph:
        raise ConfigError(f"the graph has no node {node}; `lego-query show DB REF` lists its nodes")
    if colour_by_level is not None and colour_by_level not in graph.levels:
        raise ConfigError(f"--colour-by-level must be one of the graph's levels {graph.levels}, got {colour_by_level}")


def check_field(graph, n: int, path: Path) -> None:
    """Refuse a field of `n` Gaussians that is not the one `graph` indexes."""
    expected = graph.attrs.get("n_gaussians")
    t = graph.table
    if isinstance(expected, int) and expected != n:
        raise ConfigError(f"{path} has {n} Gaussians but the graph was built from a field of {expected}: "
                          "pass --gaussians PLY with that field")
    if len(t.members) and int(t.members.max()) >= n:
        raise ConfigError(f"{path} has {n} Gaussians but the graph's segments name Gaussian {int(t.members.max())}: "
                          "pass --gaussians PLY with the field the graph was built from")


def label_field(field: Gaussians, graph, colour_by_level: int | None = None) -> Gaussians:
    """`field` with the per-level segment properties as extras (module docstring) and, with
    `colour_by_level`, the splats coloured by their node at that level. The field is changed in place
    and returned (the properties it read are written back unchanged)."""
    from lego.viz import node_colors

    n = len(field)
    check_options(graph, colour_by_level=colour_by_level)
    check_field(graph, n, Path("the field"))
    levels, ids, conf = level_labels(graph, n)
    palette = node_colors(int(graph.ids.max(initial=0)) + 1)  # row 0 (the root's dark grey): no node
    for j, level in enumerate(levels):
        rgb = palette[np.maximum(ids[j], 0)]
        field.extras[f"{PROPERTY_PREFIX}segment_{level}"] = torch.from_numpy(ids[j].astype(np.int32))
        field.extras[f"{PROPERTY_PREFIX}confidence_{level}"] = torch.from_numpy(conf[j])
        for c, name in enumerate(("red", "green", "blue")):
            field.extras[f"{PROPERTY_PREFIX}{name}_{level}"] = torch.from_numpy(np.ascontiguousarray(rgb[:, c]))
    if colour_by_level is not None:
        rgb = torch.from_numpy(palette[np.maximum(ids[levels.index(colour_by_level)], 0)])
        sh = torch.zeros_like(field.sh)
        sh[:, 0, :] = rgb_to_sh_dc(rgb)
        field.sh = sh
    return field


def segment_field(field: Gaussians, graph, node_id: int) -> Gaussians:
    """The Gaussians of node `node_id` of `graph` (all its members), with the field's stored values."""
    from lego.scene.ply import ply_subset

    check_options(graph, node=node_id)
    members = graph.node(node_id).members
    if not members.size:
        raise PlyError(f"node {node_id} holds no Gaussians (its graph was exported without members)")
    return ply_subset(field, torch.from_numpy(members.astype(np.int64)))
