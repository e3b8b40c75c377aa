"""`lego demo`: the whole system on the embedded default, in one command.

Synthesise the default synthetic scene (`lego.synthetic`, tabletop preset), build its scene graph
with the full pipeline (`lego.pipeline`), commit it to ``OUT/scene.db``, answer example queries —
single phrases with the flat protocol of Supp B and compound instructions with Chain-of-Retrieval —
and say for each whether the answer is the ground-truth node. Pictures: per-level segment renders
(``segments.png``) and each query's answer nodes and context highlighted in the view that shows
them together, with a legend (``query_<i>.png``, `lego.viz.save_answer_picture`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DEMO_ITERATIONS", "DemoResult", "demo_options", "run_demo"]

# Single phrases whose label several parts share (flat retrieval must pick among them) and one
# unique object; compound queries come from the ground truth (lego.eval.queries).
_FLAT_PHRASES = ("handle", "petal", "mug")

# Feature iterations of the demo (the pipeline's default is the paper's 10,000). Measured on tabletop
# seed 0, 2 cores (`lego build --iterations N` then `lego eval scene`): 5,000 iterations train in
# 160 s and score as 10,000 do (mean per-level 3D mIoU 0.624 vs 0.629; CoR mIoU 0.67 vs 0.58, flat
# 0.46 vs 0.46); 5,000 keep `lego demo` under 5 minutes (3 min 11 s measured on 13 Dec 2026; with
# 10,000 it would take about 5.5).
DEMO_ITERATIONS = 5_000


@dataclass
class DemoResult:
    out: Path
    db: Path
    seconds: dict[str, float]
    settings: dict[str, Any] = field(default_factory=dict)  # preset, overrides and the query settings used
    answers: list[dict[str, Any]] = field(default_factory=list)
    pictures: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "db": str(self.db), "seconds": self.seconds, "settings": self.settings,
                "answers": self.answers, "pictures": self.pictures}


def demo_options(options, iterations: int | None = None, train_seed: int = 0):
    """The demo's `lego.config.BuildOptions`: `options` on synthetic masks and encoder, with `iterations`
    feature iterations (default `DEMO_ITERATIONS`) and `train_seed` for training and the tree."""
    options = replace(options, masks="synthetic", encoder="synthetic").with_train_seed(train_seed)
    return replace(options, features=replace(options.features,
                                             iterations=DEMO_ITERATIONS if iterations is None else iterations))


def _ground_truth_match(truth, members: np.ndarray, universe: np.ndarray) -> tuple[int, float]:
    """The ground-truth node (any depth) whose Gaussians have the highest IoU with `members`,
    counted over `universe` (the Gaussians the segmentation kept)."""
    inside = np.isin(universe, members)
    n_pred = int(inside.sum())
    best, best_iou = -1, 0.0
    for depth in range(1, truth.max_depth + 1):
        ids = truth.gaussian_ids[universe, depth]
        fg = ids >= 0
        size = np.bincount(ids[fg], minlength=len(truth.nodes))
        inter = np.bincount(ids[fg & inside], minlength=len(truth.nodes))
        iou = inter / np.maximum(n_pred + size - inter, 1)
        iou[[n.id for n in truth.nodes if n.depth != depth]] = 0.0  # deeper maps repeat shallow leaves
        node = int(np.argmax(iou))
        if iou[node] > best_iou:
            best, best_iou = node, float(iou[node])
    return best, best_iou


def _same_scene(scene: Path, preset: str, seed: int, resolution: int | None, profiles: tuple[str, str]) -> bool:
    """Is `scene` a finished `lego synth` output of this preset, seed, resolution and (SAM, encoder)
    profiles (so a rerun reuses it)? A scene that recorded no profiles was made with ``mild`` ones."""
    import json

    from lego.synthetic import PRESETS

    try:
        gt = json.loads((scene / "gt.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    wanted = resolution or (PRESETS[preset].resolution if preset in PRESETS else None)
    return (gt.get("preset") == preset and gt.get("seed") == seed
            and gt.get("preset_settings", {}).get("resolution") == wanted
            and (gt.get("sam_profile", "mild"), gt.get("encoder_profile", "mild")) == profiles)


def run_demo(out: str | Path = "demo-out", *, preset: str = "tabletop", seed: int = 0,
             resolution: int | None = None, settings=None, n_compound: int = 4,
             sam_profile: str = "realistic", encoder_profile: str = "realistic",
             overwrite: bool = False, quiet: bool = False) -> DemoResult:
    """Synthesise, build, commit and query the default scene (see the module docstring); `seed` is
    the scene's; the profiles are the simulated sensors' (`lego synth --sam-profile/--encoder-profile`).
    `settings`: a `lego.config.Settings` (default: the defaults through `demo_options`)."""
    from lego.eval.queries import generate_queries
    from lego.config import resolve
    from lego.pipeline import build_scene
    from lego.render.contributions import Contributions
    from lego.scene.loaders import load_scene
    from lego.segment import SegmentTree
    from lego.synthetic import load_ground_truth, synthesize
    from lego.viz import front_ids, save_answer_picture, save_segment_renders
    from lego_graph import query as q
    from lego_graph.encoders import resolve_text_encoder

    out = Path(out)
    settings = settings or resolve(adjust=demo_options)
    settings.validate()  # before anything is written
    options = settings.build
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    if overwrite or not _same_scene(out / "scene", preset, seed, resolution, (sam_profile, encoder_profile)):
        synthesize(out / "scene", preset, seed, resolution=resolution, sam_profile=sam_profile,
                   encoder_profile=encoder_profile, overwrite=overwrite, quiet=quiet)
    seconds["synth"] = time.perf_counter() - t0

    truth = load_ground_truth(out / "scene")
    # Zero-shot node labels from the names of the things in the scene (what a user would list in a
    # --vocabulary file); they only make answers readable, queries never use them.
    options = replace(options, vocabulary=sorted({n.label for n in truth.nodes if n.depth > 0}))
    t1 = time.perf_counter()
    db = out / "scene.db"
    built = build_scene(out / "scene", db=db, scene=f"{preset}-{seed}", message="lego demo", options=options,
                        run_dir=out / "run", quiet=quiet)
    seconds["build"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    graph = built.graph
    model = q.default_model(graph)
    encoder = resolve_text_encoder(model)
    universe = np.unique(np.concatenate([n.members for n in graph.at_level(1)]))
    record = load_scene(out / "scene")
    stems = [Path(p).stem for p in record.image_paths]
    result = DemoResult(out, db, seconds, {**settings.record(), "query": asdict(settings.query)})
    compound = [g for g in generate_queries(truth) if len(g.objects) == 3][:n_compound]
    targets = {g.text: g.target for g in compound}
    fronts = None  # per view: the front-most Gaussian of each pixel, for the answer pictures
    for i, text in enumerate([*_FLAT_PHRASES, *targets]):
        flat_levels = {"levels": settings.query.flat_levels} if text in _FLAT_PHRASES else {}
        res = q.query(graph, text, encoder=encoder, model_id=model, **settings.query.options(), **flat_levels)
        answer: dict[str, Any] = {"query": text, "mode": res.mode, "nodes": None, "ok": False}
        result.answers.append(answer)
        if not res.results:
            continue
        hits = res.results if res.mode == "flat" else res.results[:1]
        matches = [_ground_truth_match(truth, graph.node(h.node_id).members, universe) for h in hits]
        best = graph.node(res.best.node_id)
        answer.update({
            "nodes": [h.node_id for h in hits], "level": best.level, "score": round(res.best.score, 4),
            "path": [{"object": s.object, "node": s.node_id, "score": round(s.score, 4)} for s in res.best.path],
            "ground_truth": [{"node": n, "label": truth.nodes[n].label if n >= 0 else None, "iou": round(iou, 3)}
                             for n, iou in matches],
        })
        if text in targets:  # compound: the one right answer is known
            target = targets[text]
            answer["target"] = {"node": target, "label": truth.nodes[target].label}
            answer["ok"] = matches[0][0] == target and matches[0][1] >= 0.5
        else:  # a phrase: every returned node must be an instance of it
            answer["ok"] = all(n >= 0 and truth.nodes[n].label == text and iou >= 0.5 for n, iou in matches)
        if fronts is None:
            fronts = front_ids(out / "run", stems)
        pic = save_answer_picture(out / f"query_{i}.png", graph, res, record.image, fronts, stems)
        answer["picture"] = str(pic)
        result.pictures.append(str(pic))

    tree = SegmentTree.load(out / "run" / "tree" / "tree.npz")
    views = list(range(0, len(stems), max(1, len(stems) // 4)))[:4]
    contribs = [Contributions.load(out / "run" / "contributions" / f"{stems[v]}.npz") for v in views]
    images = [record.image(v) for v in views]
    seg = save_segment_renders(out / "segments.png", tree, contribs, images=images)
    result.pictures.insert(0, str(seg))
    seconds["queries"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t0
    return result
