"""End-to-end evaluation of a built synthetic scene: levels, segments and compound queries.

Reads the run directory a `lego build` left (masks, levels, scales, contributions, tree) and the graph
it committed to the database, and scores every stage against the scene's ground truth with the
stage metrics: the level stage's view consistency and level agreement beside the granularity and
scale baselines on the same masks (`lego.eval.levels`), the tree's per-level 3D mIoU over every
Gaussian with precision and recall (`lego.eval.segments`), and the generated queries, negatives
included (`lego.eval.queries`). Nothing is recomputed but the scores, so it takes seconds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lego.errors import SceneError

__all__ = ["evaluate_scene", "checkout_build"]


def _check_graph(graph, means: np.ndarray, scene_dir: Path, what: str, fix: str) -> None:
    """Refuse a graph built from other Gaussians than the scene's: every node's bounding box (that of
    its body, a subset of its members) must lie in the box of its members' centres in this scene."""
    nodes = [n for n in graph.nodes.values() if n.members.size]
    ids = np.unique(np.concatenate([n.members for n in nodes])) if nodes else np.zeros(0, np.int64)

    def fits(node) -> bool:
        pts = means[node.members]
        return bool((pts.min(0) <= node.bbox_min + 1e-6).all() and (node.bbox_max <= pts.max(0) + 1e-6).all())

    if ids.size and (ids[-1] >= len(means) or not all(fits(n) for n in nodes)):
        raise SceneError(f"{what} was built from other Gaussians than {scene_dir}: its nodes hold {ids.size} "
                         f"Gaussians with ids up to {ids[-1]}, the ground truth has {len(means)}, and the nodes' "
                         f"boxes do not fit those Gaussians here; {fix}")


def _build_record(run: Path) -> dict | None:
    """The preset and overrides the build in `run` recorded (`lego.config.BuildOptions.record`), or None."""
    import json

    try:
        settings = json.loads((run / "settings.json").read_text())
    except (OSError, ValueError):
        return None
    return {"preset": settings.get("preset"), "overrides": settings.get("overrides")}


def checkout_build(db: str | Path, ref: str | None, scene_dir: Path):
    """(graph, source) of version `ref` in `db`; without `ref`, the latest version of the scene named
    after `scene_dir`'s folder, else of the database's only scene. source: db, scene and version id."""
    from lego_graph import store
    from lego_graph.errors import DatabaseNotFound

    if not Path(db).exists():
        raise DatabaseNotFound(f"database {db} does not exist")
    with store.open(db, readonly=True) as st:
        if ref is None:
            scenes = st.scenes()
            name = scenes[0] if len(scenes) == 1 and Path(scene_dir).name not in scenes else Path(scene_dir).name
            ref = f"{name}@latest"
        version = st.resolve(ref)
        graph = st.checkout(version.id)
    return graph, {"db": str(db), "scene": version.scene, "version": version.id}


def evaluate_scene(scene_dir: str | Path, *, db: str | Path | None = None, ref: str | None = None,
                   run_dir: str | Path | None = None, n_queries: int | None = None,
                   query=None, query_seed: int = 0) -> dict[str, Any]:
    """Scores of the build of `scene_dir` (graph from `db` at `ref`, default the latest version of the
    scene named after the folder, or of the database's only scene; without `db`, the run directory's
    own graph). The graph must be made of the scene's Gaussians (`SceneError` otherwise); the result
    says which one was scored (``graph``: db, scene and version id, or the run directory). `query`: a
    `lego_graph.settings.QuerySettings` (default its defaults); ``settings`` in the result holds it and
    the preset and overrides the run's build recorded (``<run>/settings.json``, None when absent);
    `query_seed` draws the queries' phrasings and words (`generate_queries`)."""
    from dataclasses import asdict

    from lego_graph.settings import QuerySettings

    from lego.eval.levels import global_scale_thresholds, granularity_levels, match_masks, scale_levels, score_levels
    from lego.eval.queries import evaluate_queries, generate_queries
    from lego.eval.segments import score_tree
    from lego.masks.maskset import MaskSet
    from lego.pipeline import _load_list, load_run
    from lego.render.contributions import Contributions
    from lego.scene.loaders import load_scene
    from lego.segment import SegmentTree
    from lego.synthetic import load_ground_truth

    scene_dir = Path(scene_dir)
    if not (scene_dir / "gt.json").exists():
        raise SceneError(f"{scene_dir} has no gt.json: `lego eval scene` needs a synthetic scene (lego synth)")
    run = Path(run_dir) if run_dir is not None else scene_dir / "lego-run"
    for stage in ("masks", "levels", "contributions", "tree"):
        if not (run / stage / "manifest.json").exists():
            raise SceneError(f"{run} has no finished {stage!r} stage: run `lego build {scene_dir}` first")
    truth = load_ground_truth(scene_dir)
    record = load_scene(scene_dir)
    if record.gaussians is None:
        raise SceneError(f"{scene_dir} has no Gaussian field (gaussians.ply): the graph cannot be checked against it")
    queries = generate_queries(truth, limit=n_queries, seed=query_seed)  # first: a bad limit or ref fails before the scoring
    if db is not None:
        graph, source = checkout_build(db, ref, scene_dir)
        what = f"version {source['version']} of scene {source['scene']!r} in {db}"
        fix = "pass the --db / --ref of this scene's build"
    else:
        graph = load_run(run)
        source = {"run_dir": str(run)}
        what = f"the graph of {run}"
        fix = "pass the --run-dir of this scene's build"
    _check_graph(graph, np.asarray(record.gaussians.means), scene_dir, what, fix)
    stems = [Path(p).stem for p in record.image_paths]
    masks = [MaskSet.load(run / "masks" / f"{s}.npz") for s in stems]
    levels = _load_list(run / "levels" / "levels.npz")
    scales = _load_list(run / "levels" / "scales.npz")
    n_levels = json.loads((run / "levels" / "levels.json").read_text())["n_levels"]
    matches = match_masks(masks, truth)
    level_scores = {
        "lego": score_levels(levels, matches, truth, "lego"),
        "granularity": score_levels(granularity_levels(masks), matches, truth, "granularity"),
        "scale": score_levels(scale_levels(masks, scales, global_scale_thresholds(scales, max(n_levels, 1))),
                              matches, truth, "scale"),
    }
    tree = SegmentTree.load(run / "tree" / "tree.npz")
    contributions = [Contributions.load(run / "contributions" / f"{s}.npz") for s in stems]
    segments = score_tree(tree, truth, tree.clustered, contributions)

    query = query or QuerySettings()
    answers = evaluate_queries(graph, truth, queries, query=query)
    return {
        "scene": str(scene_dir),
        "graph": source,
        "settings": {"build": _build_record(run), "query": asdict(query)},
        "levels": {k: v.__dict__ for k, v in level_scores.items()},
        "segments": segments.to_json(),
        "coverage": tree.coverage(record.gaussians.opacities.numpy()),
        "queries": answers.to_json(),
    }
