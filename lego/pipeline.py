"""The trainer's pipeline: scene directory -> leveled, language-grounded scene graph -> database.

Stages (each writes ``<run>/<stage>/`` with a manifest, see `lego.rundir`; a rerun skips finished
stages and a changed parameter reruns exactly what depends on it):

1. ``contributions`` — top-K per-pixel contributions of every view (DESIGN.md decision 1);
2. ``masks`` — per-view `MaskSet`s from the chosen source (files, SAM ONNX, synthetic, classical);
3. ``levels`` — 3D-consistent structural levels of every mask (Sec 3.1), and the masks' mutual groups;
4. ``features`` — the identity feature field f [N, L, d] (Sec 3.2, Supp A.2), resumable, supervised by
   the mask pixels their mutual groups confirm (`lego.masks.consensus`);
5. ``tree`` — top-down recursive HDBSCAN (Sec 3.2);
6. ``grounding`` — optimal views, crops and language embeddings per segment (Sec 3.3);
7. ``graph`` — nodes, hier and adj edges (Sec 3.3, Supp A.3), written as the JSON export format,
   then committed to the database as a new version (unless the scene's latest version was built
   from the very same run digest, which is then reused).

The Gaussian field comes with the scene (``gaussians.ply`` or the INRIA layout) or from
``BuildOptions.gaussians``; a scene without one gets it from its photos beforehand with `lego.fit`
(``lego fit SCENE --out FIELD.ply``, then ``BuildOptions.gaussians = FIELD.ply``), which is not a stage.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lego.config import BuildOptions
from lego.errors import ConfigError, PlyError, SceneError
from lego.rundir import RunDir, StageRecord, digest_files, digest_params

__all__ = ["BuildResult", "build_scene", "commit_build", "load_run"]


@dataclass
class BuildResult:
    run_dir: Path
    graph: Any  # lego_graph.SceneGraph
    version: Any | None  # lego_graph.store.Version, when committed to a database
    reused_version: bool
    stages: list[StageRecord]
    digest: str = ""  # the run digest (the graph stage's): a version built from this run records it
    gaussians: Path | None = None  # the PLY of the field the graph's members index

    def to_json(self) -> dict:
        return {
            "run_dir": str(self.run_dir),
            "version": self.version.to_dict() if self.version is not None else None,
            "reused_version": self.reused_version,
            "graph": self.graph.stats(),
            "stages": [{"stage": s.stage, "skipped": s.skipped, "seconds": round(s.seconds, 3)} for s in self.stages],
        }


def _progress(quiet: bool, text: str) -> None:
    if not quiet:
        from rich.console import Console

        Console(stderr=True).print(f"[bold]{text}[/bold]")


def _stems(record) -> list[str]:
    return [Path(p).stem for p in record.image_paths]


def _save_list(folder: Path, name: str, arrays: list[np.ndarray]) -> str:
    np.savez(folder / name, **{f"v{i:04d}": a for i, a in enumerate(arrays)})
    return name


def _load_list(path: Path) -> list[np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return [z[k] for k in sorted(z.files)]


def _save_sparse(path: Path, m) -> None:
    m = m.tocsr()
    np.savez(path, indptr=m.indptr, indices=m.indices, shape=np.array(m.shape))


def _load_sparse(path: Path):
    import scipy.sparse as sp

    with np.load(path, allow_pickle=False) as z:
        n = z["indices"].size
        return sp.csr_matrix((np.ones(n, bool), z["indices"], z["indptr"]), shape=tuple(z["shape"]))


_LEVELS_FORMAT = 2  # the levels stage also writes mutual.npz (the mutual groups the supervision needs)


def _gaussians(record, options: BuildOptions):
    """The field to segment and its path, refused when it holds no Gaussian."""
    from lego.scene.ply import read_ply

    if options.gaussians is not None:
        found = read_ply(options.gaussians), Path(options.gaussians)
    elif record.gaussians is not None:
        found = record.gaussians, record.gaussians_path
    elif record.gaussians_path is not None:
        found = read_ply(record.gaussians_path), record.gaussians_path
    else:
        found = None
    if found is not None:
        if len(found[0]) == 0:
            raise PlyError(f"the Gaussian field {found[1] or record.root} holds no Gaussians: give a trained field "
                           f"(--gaussians PLY, or `lego fit {record.root} --out field.ply`)")
        return found
    raise SceneError(
        f"{record.root} has no Gaussian field: put gaussians.ply (or point_cloud/iteration_*/point_cloud.ply) "
        f"in the scene directory, or pass --gaussians PLY (train one from the photos with `lego fit {record.root} "
        "--out field.ply`)"
    )


def build_scene(
    scene_dir: str | Path,
    *,
    db: str | Path | None = None,
    scene: str | None = None,
    message: str = "",
    options: BuildOptions | None = None,
    run_dir: str | Path | None = None,
    quiet: bool = False,
) -> BuildResult:
    """Run every stage on `scene_dir` and (with `db`) commit the graph as a new version of `scene`."""
    from lego.scene.loaders import load_scene

    options = options or BuildOptions()
    scene_dir = Path(scene_dir)
    options.validate()
    from lego.language.registry import NO_ENCODER, resolve_encoder
    from lego.masks.sources import check_mask_source, parse_mask_source

    parse_mask_source(options.masks)  # every option and the database are checked before the first stage
    if db is not None:
        _check_db(Path(db))
    record = load_scene(scene_dir, downscale=options.downscale)
    gaussians, ply_path = _gaussians(record, options)
    check_mask_source(record, options.masks)  # every mask file or the SAM model folder, before any stage writes
    render = f"{scene_dir} --gaussians {options.gaussians}" if options.gaussians else str(scene_dir)
    encoder = resolve_encoder(options.encoder, scene_dir=scene_dir)
    if encoder is None and options.vocabulary:
        raise ConfigError("--vocabulary labels nodes by their embeddings: it needs an encoder, not --encoder none")
    if encoder is not None:
        _warn_if_unqueryable(encoder.model_id)  # after every check, so a refusal's Error line comes first
    run = RunDir(run_dir if run_dir is not None else scene_dir / "lego-run")
    (run.root / "settings.json").write_text(json.dumps(asdict(options), indent=1))  # the resolved settings, preset and overrides
    stems = _stems(record)
    cams = record.cameras
    geometry = digest_params({
        "viewmats": cams.viewmats, "Ks": cams.Ks, "sizes": [cams.widths, cams.heights],
        "ply": digest_files([ply_path]) if ply_path is not None else digest_params(gaussians.means),
    })
    images = digest_files([Path(p) for p in record.image_paths])

    # 1. contributions -----------------------------------------------------------------------------
    def contributions_stage(folder: Path) -> list[str]:
        from lego.render.rasterize import render_contributions

        out = []
        for v, c in enumerate(render_contributions(gaussians, cams, top_k=options.top_k, quiet=quiet)):
            c.save(folder / f"{stems[v]}.npz")
            out.append(f"{stems[v]}.npz")
        return out

    _progress(quiet, "contributions")
    s_contrib = run.run("contributions", {"top_k": options.top_k}, {"geometry": geometry}, contributions_stage)

    def contributions():
        from lego.render.contributions import Contributions

        return [Contributions.load(run.stage_dir("contributions") / f"{s}.npz") for s in stems]

    # 2. masks -------------------------------------------------------------------------------------
    def masks_stage(folder: Path) -> list[str]:
        from lego.masks.sources import masks_for_scene, save_scene_masks

        masksets = masks_for_scene(record, options.masks, quiet=quiet, cache_dir=run.root / "mask-cache")
        save_scene_masks(record, masksets, folder)
        return [f"{s}.npz" for s in stems]

    mask_inputs = {"images": images}
    if record.masks_dir is not None and Path(record.masks_dir).exists():
        mask_inputs["files"] = digest_files([Path(record.masks_dir)])
    _progress(quiet, "masks")
    s_masks = run.run("masks", {"source": options.masks, "downscale": options.downscale}, mask_inputs, masks_stage)

    def masks():
        from lego.masks.maskset import MaskSet

        return [MaskSet.load(run.stage_dir("masks") / f"{s}.npz") for s in stems]

    # 3. levels ------------------------------------------------------------------------------------
    def levels_stage(folder: Path) -> list[str]:
        from lego.levels import assign_levels, save_histogram_png

        ms = masks()
        result = assign_levels(ms, contributions(), cams, gaussians.means, options.levels, quiet=quiet)
        _save_list(folder, "levels.npz", result.levels)
        _save_list(folder, "scales.npz", result.scales)
        _save_sparse(folder / "mutual.npz", result.diagnostics.mutual)
        (folder / "levels.json").write_text(json.dumps({"n_levels": result.n_levels}))
        outputs = ["levels.npz", "scales.npz", "mutual.npz", "levels.json"]
        biggest = max(range(len(ms)), key=lambda v: len(ms[v]), default=None)
        if biggest is not None and len(ms[biggest]):
            mask = int(np.argmax(result.levels[biggest]))  # a fine mask: its region shows several peaks
            if result.levels[biggest][mask] > 0:
                save_histogram_png(result, biggest, mask, folder / "histogram.png")
                outputs.append("histogram.png")
        return outputs

    _progress(quiet, "levels")
    s_levels = run.run("levels", {"params": options.levels, "format": _LEVELS_FORMAT},
                       {"masks": s_masks.digest, "contributions": s_contrib.digest}, levels_stage)
    n_levels = json.loads((run.stage_dir("levels") / "levels.json").read_text())["n_levels"]
    if n_levels == 0:
        raise SceneError(f"no mask of {scene_dir} survived level assignment: "
                         + _field_hint(contributions(), render, f"check the masks ({options.masks})"))

    # 4. features ----------------------------------------------------------------------------------
    def features_stage(folder: Path) -> list[str]:
        from lego.features import train_features
        from lego.indicator import supervise

        levels = _load_list(run.stage_dir("levels") / "levels.npz")
        mutual = _load_sparse(run.stage_dir("levels") / "mutual.npz")
        sup = supervise(masks(), levels, n_levels, options.features, contributions(), mutual)
        state = train_features(contributions(), sup, len(gaussians), n_levels, options.features,
                               run_dir=folder, resume=True, quiet=quiet)
        np.save(folder / "features.npy", state.features.detach().numpy().astype(np.float32))
        return ["features.npy"]

    _progress(quiet, f"features ({n_levels} levels)")
    s_features = run.run("features", options.features, {"levels": s_levels.digest}, features_stage, resume=True)

    # 5. tree --------------------------------------------------------------------------------------
    def tree_stage(folder: Path) -> list[str]:
        from lego.segment import build_tree, segmentable_gaussians

        feats = np.load(run.stage_dir("features") / "features.npy", allow_pickle=False)
        include = segmentable_gaussians(gaussians.opacities.numpy(), contributions(), min_opacity=options.min_opacity)
        tree = build_tree(feats, max_level=n_levels, include=include, means=gaussians.means, config=options.tree,
                          quiet=quiet)
        tree.save(folder / "tree.npz")
        return ["tree.npz", "tree.json"]

    _progress(quiet, "tree")
    s_tree = run.run("tree", {"tree": options.tree, "min_opacity": options.min_opacity},
                     {"features": s_features.digest}, tree_stage)

    def tree():
        from lego.segment import SegmentTree

        return SegmentTree.load(run.stage_dir("tree") / "tree.npz")

    if len(tree()) < 2:
        raise SceneError(
            f"the segmentation of {scene_dir} found no segments below the whole scene (features trained for "
            f"{options.features.iterations} iterations): "
            + _field_hint(contributions(), render, "train longer (--iterations) or check the masks")
        )

    # 6. grounding ---------------------------------------------------------------------------------
    grounding, graph_config = options.grounding, options.graph
    def grounding_stage(folder: Path) -> list[str]:
        from lego.language.grounding import ground_segments

        g = ground_segments(tree(), contributions(), masks(), record.image, encoder, tau=grounding.tau,
                            background=grounding.crop_background, complete_first=grounding.complete_views_first,
                            min_iou=grounding.min_crop_iou, quiet=quiet)
        g.save(folder / "grounding.npz")
        return ["grounding.npz"]

    if encoder is not None:
        _progress(quiet, "grounding")
        s_ground = run.run(
            "grounding", {"encoder": encoder.model_id, "tau": grounding.tau, "background": grounding.crop_background,
                          "complete_first": grounding.complete_views_first, "min_iou": grounding.min_crop_iou},
            {"tree": s_tree.digest, "masks": s_masks.digest, "images": images}, grounding_stage,
        )

    # 7. graph -------------------------------------------------------------------------------------
    def graph_stage(folder: Path) -> list[str]:
        from lego.graph import build_graph
        from lego.language.grounding import Grounding
        from lego_graph.export import to_json, write_atomic

        from lego.graph import up_direction

        up = graph_config.up if graph_config.up is not None or not graph_config.relations else up_direction(cams.viewmats)[0]
        embedded = Grounding.load(folder.parent / "grounding" / "grounding.npz") if encoder is not None else None
        g = build_graph(tree(), gaussians.means, embedded,
                        opacities=gaussians.opacities, view_names=list(cams.names),
                        min_fragment=graph_config.min_fragment,
                        sphere_margin=graph_config.sphere_margin, adjacency=graph_config.adjacency,
                        vocabulary=options.vocabulary, body=options.tree,
                        encoder=encoder if options.vocabulary else None,
                        attrs=None if encoder is not None else {"encoder": NO_ENCODER},
                        up=up if graph_config.relations else None,
                        up_source="given" if graph_config.up is not None else "cameras")
        write_atomic(folder / "graph.json", to_json(g, with_embeddings=True, with_members=True))
        return ["graph.json"]

    _progress(quiet, "graph")
    s_graph = run.run("graph", {"min_fragment": graph_config.min_fragment, "adjacency": graph_config.adjacency,
                                "sphere_margin": graph_config.sphere_margin,
                                "vocabulary": options.vocabulary, "relations": graph_config.relations,
                                "up": graph_config.up},
                      {"grounding": s_ground.digest if encoder is not None else NO_ENCODER, "tree": s_tree.digest},
                      graph_stage)
    graph = load_run(run.root)

    version, reused = None, False
    if db is not None:
        version, reused = commit_build(db, scene or scene_dir.name, graph, message, options, s_graph.digest,
                                       run.root, scene_dir, ply_path)
    return BuildResult(run.root, graph, version, reused, list(run.records), s_graph.digest, ply_path)


def load_run(run_dir: str | Path):
    """The scene graph a finished build left in `run_dir` (``graph/graph.json``)."""
    from lego_graph.export import read_json

    path = Path(run_dir) / "graph" / "graph.json"
    if not path.exists():
        raise SceneError(f"{run_dir} holds no finished build (missing {path}); run `lego build` first")
    return read_json(path).graph


_MIN_COVERAGE = 0.05  # a field covering less of the views (alpha >= 0.5) is likely another scene's


def _field_hint(contributions, render: str, otherwise: str) -> str:
    """What to do when a stage finds nothing: check the Gaussian field when it covers under
    `_MIN_COVERAGE` of the views' pixels (a field of another scene, or in other units), else `otherwise`.
    `render`: the `lego render` arguments that show the field against the photos."""
    covered = float(np.mean([(c.alpha >= 0.5).float().mean().item() for c in contributions]))
    if covered >= _MIN_COVERAGE:
        return otherwise
    return (f"the Gaussian field covers only {100 * covered:.1f} % of the views' pixels; check that it belongs to "
            f"these cameras (`lego render {render} --compare`)")


def _warn_if_unqueryable(model_id: str) -> None:
    """lego-query loads a query's text encoder from the model id the graph records (a CLIP model by
    its name, under $LEGO_MODELS): warn at build time when that id does not resolve here."""
    from lego_graph.clip_onnx import resolve_model_dir
    from lego_graph.encoders import encoder_factory, split_model_id
    from lego_graph.errors import EncoderUnavailable

    name, arg = split_model_id(model_id)
    if name != "clip-onnx":
        if encoder_factory(name) is None:
            warnings.warn(f"the graph records its embeddings as {model_id!r}, but no encoder named {name!r} is "
                          "registered for lego-query to embed queries with (lego_graph.encoders)", stacklevel=2)
        return
    try:
        resolve_model_dir(arg)
    except EncoderUnavailable as exc:
        warnings.warn(f"the graph records its embeddings as {model_id!r}, which lego-query will not find: {exc}",
                      stacklevel=2)


def _check_db(db: Path) -> None:
    """Refuse a database path `commit_build` could not use, before any work: an existing file must be a
    lego_graph database, a new one needs its folder."""
    from lego_graph import store as store_mod
    from lego_graph.errors import DatabaseNotFound

    if not db.exists():
        if not db.parent.is_dir():
            raise DatabaseNotFound(f"cannot create the database {db}: folder {db.parent} does not exist")
        return
    store_mod.open(db).close()


def commit_build(db, scene: str, graph, message: str, options: BuildOptions, digest: str, run_dir: Path,
                 scene_dir: Path, ply_path: Path | None):
    """Commit a build's graph as a new version of `scene`, or reuse the scene's latest version when it
    was built from the same run `digest` (returned as ``(version, reused)``). The only writer of a
    build to a database: `build_scene` and `lego.batch`'s driver call it."""
    from lego_graph import store as store_mod
    from lego_graph.errors import RefNotFound

    params = {"build": asdict(options), "run_digest": digest, "run_dir": str(Path(run_dir).resolve()),
              "scene_dir": str(Path(scene_dir).resolve())}
    if ply_path is not None:  # the field the members index (`lego export-ply` reads it)
        params["gaussians"] = str(Path(ply_path).resolve())
    with store_mod.open(db, create=True) as st:
        try:
            latest = st.resolve(f"{scene}@latest")
        except RefNotFound:
            latest = None
        if latest is not None and latest.params.get("run_digest") == digest:
            return latest, True
        return st.commit(scene, graph, message or f"lego build ({options.masks}, {options.encoder})", params,
                         parent=latest.id if latest is not None else None), False
