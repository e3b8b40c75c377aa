"""Many scenes: a manifest of scene folders built in parallel on Ray, committed by one writer.

A **manifest** is a text file, one scene a line: a folder (or a glob of folders) and optional
per-scene options as ``KEY=VALUE`` words after it; ``#`` starts a comment, and words are split as a
shell splits them (quote a path with spaces). Keys (`MANIFEST_KEYS`): ``scene`` (its name in the
database, default the folder's name; not with a glob), ``run-dir`` (default ``FOLDER/lego-run``),
``masks``, ``encoder``, ``gaussians``, ``downscale``, ``iterations`` and ``train-seed`` (the
`lego build` options of the same names, with the same meaning), and any setting of a build stage as
``STAGE.FIELD=VALUE`` (`lego.config`, as ``lego build --set``). Folders, globs, ``gaussians`` and
``run-dir`` are read from the manifest's own folder when relative; ``masks=files:DIR`` is read from the
scene folder, as for `lego build`. ``lego batch --paper`` and ``--set STAGE.FIELD=VALUE`` apply to
every line; a line's own options win::

    # the kitchen and the lab, then every scan of the warehouse
    scans/kitchen   masks=files:sam_masks
    scans/lab       iterations=3000 scene=lab-2026-12 levels.view_stacking=false
    warehouse/run-* masks=classical

Every line is checked before any work: the keys and values, that each folder is a scene (its cameras
parse), that no two lines build the same scene name or share a run directory. Before the tasks start,
the driver checks each scene's inputs as `lego build` does before its first stage (`check_inputs`: the
images at the line's downscale, the mask files or the SAM model folder); a scene that fails them is
reported failed, with the offending file, and is not built.

**Execution.** Each scene is one Ray task (`ray.remote`, ``cpus_per_scene`` CPUs, default 1, and
``gpus_per_scene`` GPUs) running `lego.pipeline.build_scene` without a database; the task returns the
scene's graph as the ``lego-graph`` JSON document its graph stage wrote (embeddings and memberships
included), its run digest and which stages ran. The **driver** commits each graph as it arrives
(`lego.pipeline.commit_build`), so the database has exactly one writer, as SQLite requires, and never
leaves the driver's disk; on a cluster the workers need only the scene folders and run directories
(shared storage, or the same paths on every node). A scene that fails is reported with its one-line
error and stops no other scene.

**Reruns and incremental rebuilds.** Each scene's run directory (`lego.rundir`) skips every stage
whose parameters and inputs are unchanged, and a graph from the same run digest as the scene's latest
version commits nothing (`commit_build`): a rerun of the same manifest does nothing. When a scene's
photos or masks change, exactly the stages that read them (and those downstream) rerun; the new
version's parent is the scene's previous version, and the outcome carries their `lego_graph.diff`:
the node ids added, removed and changed.
"""

from __future__ import annotations

import glob
import shlex
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from lego.errors import ConfigError, LegoError

__all__ = ["MANIFEST_KEYS", "SceneJob", "SceneOutcome", "read_manifest", "build_one", "run_batch"]

MANIFEST_KEYS = ("scene", "masks", "encoder", "gaussians", "downscale", "iterations", "train-seed", "run-dir")
_PATH_KEYS = ("gaussians", "run-dir")  # read from the manifest's folder when relative


@dataclass(frozen=True)
class SceneJob:
    """One scene of a manifest: its folder, its name in the database, its options and run directory."""

    folder: Path
    name: str
    options: Any  # lego.config.BuildOptions
    run_dir: Path
    line: int  # the manifest line it comes from


@dataclass
class SceneOutcome:
    """What became of one scene: committed (a new version), unchanged (its latest version reused) or
    failed (`error`)."""

    scene: str
    folder: str
    status: str  # "committed" | "unchanged" | "failed"
    seconds: float = 0.0  # the worker's build time
    error: str | None = None
    version: int | None = None
    parent: int | None = None
    nodes: int | None = None
    stages_run: list[str] = field(default_factory=list)  # the stages that ran (the others were reused)
    diff: dict | None = None  # against `parent`, when a new version of an existing scene was committed

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def line(self) -> str:
        """One line for people."""
        if self.status == "failed":
            return f"{self.scene}: failed after {self.seconds:.1f} s: {self.error}"
        if self.status == "unchanged":
            reran = f"; reran {', '.join(self.stages_run)}" if self.stages_run else ""
            return f"{self.scene}: unchanged, version {self.version}{reran}"
        text = f"{self.scene}: committed version {self.version} ({self.nodes} nodes) in {self.seconds:.1f} s; " \
               f"ran {', '.join(self.stages_run) or 'no stage'}"
        if self.diff is not None:
            n = self.diff["nodes"]
            text += (f"; against version {self.parent}: {n['added']} nodes added, {n['removed']} removed, "
                     f"{n['changed']} changed, {n['unchanged']} unchanged")
        return text


# manifest key -> the ``STAGE.FIELD`` settings it sets (`lego.config`), as the `lego build` option of the
# same name does
_SHORTHANDS = {"masks": ("build.masks",), "encoder": ("build.encoder",), "gaussians": ("build.gaussians",),
               "downscale": ("build.downscale",), "iterations": ("features.iterations",),
               "train-seed": ("features.seed", "tree.seed")}


def _settings_items(words: list[str], where: str, base: Path) -> tuple[dict[str, str], list[str]]:
    """A line's option words -> (``scene`` and ``run-dir`` if given, the ``STAGE.FIELD=VALUE`` items
    of the others, shorthands expanded); relative ``gaussians`` and ``run-dir`` paths are taken from
    `base`."""
    from lego.config import BUILD_STAGES, parse_override

    own: dict[str, str] = {}
    items: list[str] = []
    seen: set[str] = set()
    for word in words:
        key, eq, value = word.partition("=")
        if not eq or not value.strip() or (key not in MANIFEST_KEYS and "." not in key):
            raise ConfigError(f"{where}: {word!r} is not KEY=VALUE with a key among {', '.join(MANIFEST_KEYS)} "
                              "or a setting STAGE.FIELD")
        if key in seen:
            raise ConfigError(f"{where}: {key} is given twice")
        seen.add(key)
        if key in _PATH_KEYS and not Path(value).is_absolute():
            value = str(base / value)
        if key in ("scene", "run-dir"):
            own[key] = value
        elif key in _SHORTHANDS:
            items += [f"{setting}={value}" for setting in _SHORTHANDS[key]]
        else:
            try:
                parse_override(word, BUILD_STAGES)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None
            items.append(word)
    return own, items


def _build_options(paper: bool, items: list[str], where: str):
    """The `BuildOptions` of `--paper` and the settings `items` (later ones win), every value checked
    (a bad one is a `ConfigError` saying `where`)."""
    from lego.config import BUILD_STAGES, resolve
    from lego.language.registry import check_encoder_spec
    from lego.masks.sources import parse_mask_source

    try:
        opts = resolve(paper, items, BUILD_STAGES).build
        parse_mask_source(opts.masks)
        check_encoder_spec(opts.encoder)
    except LegoError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if opts.gaussians is not None and not Path(opts.gaussians).is_file():
        raise ConfigError(f"{where}: the Gaussian field {opts.gaussians} is not a file")
    return opts


def read_manifest(path: str | Path, *, paper: bool = False, settings: list[str] | None = None) -> list[SceneJob]:
    """The scenes of a manifest (module docstring), every line checked before any work. `paper` and
    `settings` (``STAGE.FIELD=VALUE``, as `lego build --paper --set`) apply to every line; a line's
    own options win over them."""
    from lego.scene.loaders import detect_format
    from lego_graph.errors import InvalidName
    from lego_graph.store import check_name

    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"the manifest {path} is not text: write one scene folder a line") from None
    except OSError as exc:
        raise ConfigError(f"cannot read the manifest {path}: {exc.strerror or exc}") from None
    base = path.resolve().parent
    common = list(settings or [])
    _build_options(paper, common, "the command line")
    jobs: list[SceneJob] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        where = f"{path}, line {lineno}"
        try:
            words = shlex.split(raw, comments=True)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        if not words:
            continue
        own, items = _settings_items(words[1:], where, base)
        pattern = words[0] if Path(words[0]).is_absolute() else str(base / words[0])
        if glob.has_magic(words[0]):
            folders = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_dir())
            if not folders:
                raise ConfigError(f"{where}: no folder matches {words[0]!r} (read from {base})")
            if "scene" in own:
                raise ConfigError(f"{where}: scene= names one scene but {words[0]!r} is a glob ({len(folders)} "
                                  "folders match): write one line per scene to name them")
        else:
            folders = [Path(pattern)]
            if not folders[0].is_dir():
                raise ConfigError(f"{where}: no scene folder at {words[0]!r} (read from {base})")
        build = _build_options(paper, common + items, where)
        for folder in folders:
            try:
                detect_format(folder)
            except LegoError as exc:
                raise ConfigError(f"{where}: {exc}") from None
            name = own.get("scene", folder.name)
            try:
                check_name(name, "the scene name")
            except InvalidName as exc:
                raise ConfigError(f"{where}: {exc}" + ("" if "scene" in own else "; give it scene=NAME")) from None
            run_dir = Path(own["run-dir"]) if "run-dir" in own else folder / "lego-run"
            jobs.append(SceneJob(folder, name, build, run_dir, lineno))
    if not jobs:
        raise ConfigError(f"the manifest {path} names no scene: write one scene folder a line")
    names: dict[str, int] = {}
    runs: dict[Path, int] = {}
    for job in jobs:
        if job.name in names:
            raise ConfigError(f"{path}: lines {names[job.name]} and {job.line} both build scene {job.name!r}: "
                              "give one of them scene=NAME")
        run = job.run_dir.resolve()
        if run in runs:
            raise ConfigError(f"{path}: lines {runs[run]} and {job.line} share the run directory {job.run_dir}: "
                              "give one of them run-dir=DIR")
        names[job.name], runs[run] = job.line, job.line
    return jobs


def build_one(folder: str, options, run_dir: str) -> dict[str, Any]:
    """One scene's build, as a worker runs it: the graph document, the run digest and the stages
    that ran, or the error."""
    from lego.pipeline import build_scene
    from lego_graph.errors import LegoGraphError

    t0 = time.perf_counter()
    try:
        result = build_scene(folder, db=None, options=options, run_dir=run_dir, quiet=True)
        graph = (Path(result.run_dir) / "graph" / "graph.json").read_text()
    except (LegoError, LegoGraphError) as exc:
        return {"ok": False, "error": " ".join(str(exc).split()), "seconds": time.perf_counter() - t0}
    except OSError as exc:
        return {"ok": False, "error": f"{exc.strerror or exc}: {exc.filename}" if exc.filename else str(exc),
                "seconds": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - a bug in one scene's build is reported, the others go on
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}
    return {"ok": True, "graph": graph, "digest": result.digest, "run_dir": str(result.run_dir),
            "gaussians": str(result.gaussians) if result.gaussians is not None else None,
            "stages_run": [s.stage for s in result.stages if not s.skipped], "seconds": time.perf_counter() - t0}


def _commit(db: Path, job: SceneJob, out: dict[str, Any]) -> SceneOutcome:
    from lego.pipeline import commit_build
    from lego_graph import store
    from lego_graph.export import from_json

    graph = from_json(out["graph"], source=f"the graph of {job.name}").graph
    message = f"lego batch ({job.options.masks}, {job.options.encoder})"
    version, reused = commit_build(db, job.name, graph, message, job.options, out["digest"], Path(out["run_dir"]),
                                   job.folder, Path(out["gaussians"]) if out["gaussians"] else None)
    diff = None
    if not reused and version.parent is not None:
        with store.open(db, readonly=True) as st:
            full = st.diff(version.parent, version.id).to_dict()
        diff = {k: full[k] for k in ("nodes", "edges", "added", "removed", "changed")}
    return SceneOutcome(job.name, str(job.folder), "unchanged" if reused else "committed", out["seconds"],
                        version=version.id, parent=version.parent, nodes=len(graph), stages_run=out["stages_run"],
                        diff=diff)


def _check_db(db: Path) -> None:
    from lego_graph import store
    from lego_graph.errors import DatabaseNotFound

    if db.exists():
        store.open(db, readonly=True).close()  # a foreign or damaged file is refused before any work
    elif not db.parent.is_dir():
        raise DatabaseNotFound(f"cannot create the database {db}: folder {db.parent} does not exist")


def _check_address(address: str) -> None:
    """`ConfigError` when nothing listens at a ``HOST:PORT`` address (Ray itself would retry for
    minutes); ``auto``, ``local`` and ``ray://`` addresses are Ray's to resolve."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as exc:
        raise ConfigError(f"no Ray cluster answers at {address} ({exc.strerror or exc}): start one with "
                          "`ray start --head`, or give the address it printed") from None


def check_inputs(job: SceneJob) -> str | None:
    """What `lego build` checks before its first stage, for one scene: its images at the job's
    downscale and its mask files or SAM model folder. The one-line error, or None when they pass."""
    from lego.masks.sources import check_mask_source
    from lego.scene.loaders import load_scene

    try:
        check_mask_source(load_scene(job.folder, downscale=job.options.downscale), job.options.masks)
    except LegoError as exc:
        return f"its inputs, checked before any work: {exc}"
    return None


def run_batch(jobs: list[SceneJob], db: str | Path, *, address: str | None = None, workers: int | None = None,
              cpus_per_scene: float = 1.0, gpus_per_scene: float = 0.0,
              progress: Callable[[str], None] | None = None) -> list[SceneOutcome]:
    """Build `jobs` on Ray, on a local cluster of `workers` CPUs (all of them when None) or on the
    cluster at `address` (or on the cluster this process already joined with ``ray.init``, which then
    stays up), and commit each graph to `db` from this process as it arrives. Each task
    takes `cpus_per_scene` CPUs (Ray gives it as many threads) and `gpus_per_scene` GPUs. `progress`
    gets one line per finished scene. Returns one outcome per job, in manifest order."""
    import ray

    db = Path(db)
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if address is not None and workers is not None:
        raise ConfigError("workers sizes a local cluster; a cluster at an address has its own CPUs")
    if gpus_per_scene < 0:
        raise ConfigError(f"gpus per scene must be >= 0, got {gpus_per_scene}")
    if cpus_per_scene <= 0:
        raise ConfigError(f"cpus per scene must be > 0, got {cpus_per_scene}")
    started = not ray.is_initialized()
    if not started and (address is not None or workers is not None):
        raise ConfigError("this process already runs Ray (ray.init), whose cluster the scenes go to: leave out "
                          "workers and address")
    _check_db(db)
    if started and address is not None:
        _check_address(address)
    say = progress or (lambda _text: None)
    if started:
        where: dict[str, Any] = {"address": address} if address else {"num_cpus": workers}
        if not address and not gpus_per_scene:
            where["num_gpus"] = 0
        ray.init(**where, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        resources = ray.cluster_resources()
        for kind, asked in (("CPU", cpus_per_scene), ("GPU", gpus_per_scene)):
            if asked > resources.get(kind, 0):
                raise ConfigError(f"each scene asks for {asked:g} {kind}s but the Ray cluster has "
                                  f"{resources.get(kind, 0):g}: lower --{kind.lower()}s-per-scene")
        task = ray.remote(build_one).options(num_cpus=cpus_per_scene, num_gpus=gpus_per_scene, max_retries=0)
        t0 = time.perf_counter()
        outcomes: list[SceneOutcome | None] = [None] * len(jobs)
        for i, job in enumerate(jobs):  # a scene whose inputs fail is not built
            problem = check_inputs(job)
            if problem is not None:
                outcomes[i] = SceneOutcome(job.name, str(job.folder), "failed", 0.0, error=problem)
        pending = {task.remote(str(job.folder), job.options, str(job.run_dir)): i
                   for i, job in enumerate(jobs) if outcomes[i] is None}
        say(f"{len(pending)} scenes on {resources.get('CPU', 0):g} CPUs" +
            (f" and {resources.get('GPU', 0):g} GPUs" if gpus_per_scene else "") +
            (f" ({len(jobs) - len(pending)} refused by the input checks)" if len(pending) < len(jobs) else ""))
        for k, outcome in enumerate((o for o in outcomes if o is not None), 1):
            say(f"[{k}/{len(jobs)}, 0 s] {outcome.line()}")
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            job = jobs[i]
            try:
                out = ray.get(done[0])
            except Exception as exc:  # noqa: BLE001 - a worker that died: that scene fails, the others go on
                out = {"ok": False, "error": f"its worker failed: {' '.join(str(exc).split())}", "seconds": 0.0}
            if out["ok"]:
                try:
                    outcome = _commit(db, job, out)
                except Exception as exc:  # noqa: BLE001 - a commit refused for one scene stops no other
                    outcome = SceneOutcome(job.name, str(job.folder), "failed", out["seconds"],
                                           error=f"the commit failed: {' '.join(str(exc).split())}")
            else:
                outcome = SceneOutcome(job.name, str(job.folder), "failed", out["seconds"], error=out["error"])
            outcomes[i] = outcome
            finished = len(jobs) - len(pending)
            say(f"[{finished}/{len(jobs)}, {time.perf_counter() - t0:.0f} s] {outcome.line()}")
        return [o for o in outcomes if o is not None]
    finally:
        if started:
            ray.shutdown()
