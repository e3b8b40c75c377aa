"""End-to-end evaluation of a built synthetic scene: levels, segments and compound queries.

Reads the run directory a `lego build` left (masks, levels, contributions, tree) and the graph it
committed to the database, and scores every stage against the scene's ground truth with the
stage metrics (`lego.eval.levels`, `lego.eval.segments`, `lego.eval.queries`). Nothing is
recomputed but the scores, so it takes seconds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lego.errors import SceneError

__all__ = ["evaluate_scene"]


def evaluate_scene(scene_dir: str | Path, *, db: str | Path | None = None, ref: str | None = None,
                   run_dir: str | Path | None = None, n_queries: int | None = None,
                   beam: int | None = None) -> dict[str, Any]:
    """Scores of the build of `scene_dir` (graph from `db` at `ref`, default the latest version of the
    scene named after the folder, or of the database's only scene; without `db`, the run directory's
    own graph)."""
    from lego.eval.levels import match_masks, score_levels
    from lego.eval.queries import evaluate_queries, generate_queries
    from lego.eval.segments import score_tree
    from lego.eval.levels import granularity_levels
    from lego.masks.maskset import MaskSet
    from lego.pipeline import load_run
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
    if db is not None:  # first, so that a wrong ref fails before the scoring work
        from lego_graph import store

        with store.open(db) as st:
            if ref is None:  # the scene named after the folder, else the database's only scene
                scenes = st.scenes()
                name = scenes[0] if len(scenes) == 1 and scene_dir.name not in scenes else scene_dir.name
                ref = f"{name}@latest"
            graph = st.checkout(ref)
    else:
        graph = load_run(run)
    truth = load_ground_truth(scene_dir)
    record = load_scene(scene_dir)
    stems = [Path(p).stem for p in record.image_paths]
    masks = [MaskSet.load(run / "masks" / f"{s}.npz") for s in stems]
    with np.load(run / "levels" / "levels.npz", allow_pickle=False) as z:
        levels = [z[k] for k in sorted(z.files)]
    matches = match_masks(masks, truth)
    level_scores = {
        "lego": score_levels(levels, matches, truth, "lego"),
        "granularity": score_levels(granularity_levels(masks), matches, truth, "granularity"),
    }
    tree = SegmentTree.load(run / "tree" / "tree.npz")
    contributions = [Contributions.load(run / "contributions" / f"{s}.npz") for s in stems]
    include = np.zeros(tree.n_gaussians, bool)  # the clustered Gaussians: each level partitions them
    for node in tree.at_level(1):
        include[node.gaussians] = True
    segments = score_tree(tree, truth, include, contributions)

    queries = generate_queries(truth, limit=n_queries)
    answers = evaluate_queries(graph, truth, queries, beam=beam)
    return {
        "scene": str(scene_dir),
        "levels": {k: v.__dict__ for k, v in level_scores.items()},
        "segments": segments.to_json(),
        "queries": answers.to_json(),
    }
