"""The identity feature field and its training (paper Sec 3.2, Supp A.2, Supp B).

Every Gaussian carries a composite identity feature ``f in R^{L x d}`` (L = 8 levels, d = 8 dims
by default, Supp B); level k reads only row ``f_k`` ("Level Feature Embedding", Sec 3.2). Geometry
is frozen, so the rendered feature of pixel p at level k is the gather
``F_k(p) = sum_t w[p, t] f_k[ids[p, t]]`` over the pixel's precomputed top-K contributors
(`lego.render.contributions.gather_features`, DESIGN.md decision 1). Each iteration (Supp B) takes
one training view, 4 sampled levels and 1,500 sampled pixels; only the sampled levels are gathered
and only they receive gradients.

Losses, per sampled level k over the pair batch B of the view (Sec 3.2 Eqs. 3-5, Supp A.2 Eq. 11;
computed in `lego.feature_losses`):

- ``L_contrast = sum_{(i,j) in B} w_k^{ij} (1 - 2 I_k(i,j)) S(F_k^i, F_k^j)`` with ``S = cos`` for
  positive pairs and ``max(0, cos)`` for negative pairs (the zero-clamp), and the area weights
  ``w_k`` normalised to sum to 1 over B within the level (they arrive so in the `PairBatch`);
- ``L_pos = I_k(i,j) ||F_k^i - F_k^j||^2``;
- ``L_3d = |1 - ||f_k|| |`` on primitive features, ``L_2d = |1 - ||F_k^i|| |`` on rendered ones.

Where the paper is silent (``bench/bench_features.py --sweep`` trains and scores each alternative
on the synthetic world; ``docs/features.md`` explains them with their figures, ``docs/deviations.md``
gives each deviation's):

- **Reductions.** L_contrast is summed over B with the normalised weights (so every level weighs 1,
  as Supp A.2 says); L_pos, unweighted in the paper, is averaged over B (uniform 1/|B|, negatives
  contributing 0); L_3d over the Gaussians it applies to, L_2d over the sampled *opaque* pixels.
  Each is then averaged over the sampled levels.
- **Which pixels L_2d applies to**: those whose gathered weight ``sum_t w[p, t]`` (the pixel's
  opacity kept by the top K) is at least ``l2d_min_weight`` (0.9). A partly background pixel
  renders ``||F|| <= sum_t w < 1``, so pushing it to unit length would fight L_3d.
- **Loss weights** (the paper gives none): ``w_contrast = w_pos = w_3d = w_2d = 1``. Weaker norm
  terms let L_pos shrink the features.
- **Where L_3d applies**: to the Gaussians gathered in the iteration at the sampled levels, the only
  ones the rendered losses move; a Gaussian never rendered carries no identity signal and does not
  enter the tree (`lego.segment`). An iteration stays O(P K) instead of O(N).
- **Adam** is lazy (``sparse_adam=True``): only the (Gaussian, level) entries gathered in an
  iteration are updated, each with its own step count for bias correction. Dense Adam also moves
  untouched entries by stale momentum and costs O(N L d).
- **Constant learning rate** ``lr`` = 0.01 (the paper names Adam only). A decay to 0.001 curbed
  late drift on small scenes but left the room preset, whose entries get far fewer updates,
  under-trained.
- *Deviation* — **the supervision's masks are confirmed across views** (``min_view_support`` =
  0.25; `lego.masks.consensus`): a mask pixel whose heaviest Gaussian fewer than a quarter of the
  mask's mutual partners hold leaves the supervision. SAM's masks leak over object boundaries, and
  a leaked pixel's positives pull touching objects together. ``min_view_support=0`` is the paper's
  rule.
- **Initialisation**: each f_k is a random unit vector (seeded), already satisfying L_3d.
- **Pixel sampling mix** (the paper samples by ``p(i)`` "alongside uniform sampling", no ratio):
  ``uniform_fraction = 0.25`` of the 1,500 pixels are uniform, the rest by ``p(i)``
  (`lego.indicator.ViewSupervision.sample_pixels`). More uniform pixels spend the batch on large
  masks and leave the small parts fewer pairs; with none, touching objects merge more often at
  level 1.
- **Levels and view sampling**: each iteration draws one view uniformly, then
  ``levels_per_iter`` distinct levels uniformly (fewer where fewer are on offer). Rows above
  ``n_levels`` (the level stage's count, at most L) are never trained.
- *Deviation* — **a view trains the levels of its own masks** (``level_sampling="own"``; ``"all"``
  draws from the ``n_levels`` levels in use, the paper's "randomly sample 4 levels"). At a level
  where a view has no mask, every pixel inherits a coarser mask (Supp A.1), so the level only
  repeats a coarser one's pairs there; where a finer structure exists that SAM did not cut out in
  that view, those pairs pull its parts together against the views that did (the default scene's
  petals are cut out in 3 of its 38 views).

Running state lives in an explicit `FeatureState` (features, Adam moments, step counts, iteration,
random generator); `FeatureConfig` holds settings only (the gsplat strategy style). Checkpoints are
``torch.save`` of a flat dict of tensors, read back with ``weights_only=True``; resuming from the
last checkpoint continues the exact random stream, so an interrupted run ends bit-identical to an
uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pickle
import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import torch
from torch import Tensor

from lego.config import FeatureConfig
from lego.errors import ConfigError, RunDirError
from lego.feature_losses import PairIndex, batch_losses, pair_index
from lego.kernels import adam_rows
from lego.render.contributions import Contributions, gather_features

if TYPE_CHECKING:  # the indicator module is the level stage's; only its types are used here
    from lego.indicator import PairBatch, ViewSupervision
    from lego.scene.cameras import Cameras
    from lego.scene.gaussians import Gaussians

__all__ = [
    "FeatureState",
    "init_state",
    "sample_levels",
    "view_levels",
    "render_sampled",
    "training_step",
    "train_features",
    "check_against_rasterizer",
    "save_checkpoint",
    "load_checkpoint",
    "CONFIG_FILE",
    "CHECKPOINT_FILE",
]

CONFIG_FILE = "features_config.json"
CHECKPOINT_FILE = "features_checkpoint.pt"

# Settings that may differ between a run and its resumption (they do not change the result up to the
# iteration reached).
_RESUMABLE_FIELDS = {"iterations", "checkpoint_every", "verify_every"}


@dataclass
class FeatureState:
    """The running state of feature training (everything a checkpoint holds)."""

    features: Tensor  # [N, L, d] the identity feature field f
    exp_avg: Tensor  # [N, L, d] Adam first moment
    exp_avg_sq: Tensor  # [N, L, d] Adam second moment
    steps: Tensor  # [N, L] int32 Adam steps taken by each (Gaussian, level) entry
    n_levels: int  # levels in use (trained rows are 1..n_levels)
    iteration: int  # iterations done
    generator: torch.Generator  # the one random stream of training (views, levels, pixels, pairs)
    last: dict[str, float] = field(default_factory=dict)  # loss terms of the last iteration
    checks: list[dict[str, float]] = field(default_factory=list)  # verify_every results

    @property
    def n_gaussians(self) -> int:
        return int(self.features.shape[0])


def init_state(n_gaussians: int, n_levels: int, config: FeatureConfig) -> FeatureState:
    """A fresh state: random unit f_k for every Gaussian and level, zero moments, seeded generator."""
    config.validate()
    if n_gaussians < 1:
        raise ConfigError(f"feature training needs at least one Gaussian, got {n_gaussians}")
    if not 1 <= n_levels <= config.n_levels:
        raise ConfigError(
            f"{n_levels} levels in use but the feature field has L={config.n_levels} rows: "
            f"raise FeatureConfig.n_levels or lower the level count"
        )
    g = torch.Generator().manual_seed(config.seed)
    f = torch.randn(n_gaussians, config.n_levels, config.dim, generator=g)
    f = f / f.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return FeatureState(
        features=f, exp_avg=torch.zeros_like(f), exp_avg_sq=torch.zeros_like(f),
        steps=torch.zeros(n_gaussians, config.n_levels, dtype=torch.int32),
        n_levels=n_levels, iteration=0, generator=g,
    )


def sample_levels(choices: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """``[S]`` int64 sorted distinct 1-based levels, S = min(count, len(choices)), drawn uniformly from
    `choices` ``[C]`` (`view_levels`)."""
    perm = torch.randperm(choices.numel(), generator=generator)[: min(count, choices.numel())]
    return choices[perm].sort().values


def view_levels(sup: "ViewSupervision", n_levels: int, config: FeatureConfig) -> Tensor:
    """``[C]`` int64 the levels an iteration on `sup`'s view draws from (module docstring, "Levels and
    view sampling"): the levels of its masks (``level_sampling="own"``; all of them for a view without
    masks) or every level in use (``"all"``)."""
    if config.level_sampling == "own" and sup.own_levels.numel():
        return sup.own_levels
    return torch.arange(1, n_levels + 1)


# -- gathering the sampled levels of the contributors ----------------------------------------------


@dataclass
class _GatherIndex:
    """The contributors of a set of pixels (none of it depends on the features)."""

    rows: Tensor  # [U] int64 distinct contributing Gaussians, ascending
    local: Tensor  # [P, K] int64 index into `rows` of each contributor, -1 for none
    weights: Tensor  # [P, K] float32 compositing weights
    kept: Tensor  # [P] float32 gathered weight sum_t w[p, t] of each pixel


def _gather_index(contributions: Contributions, pixels: Tensor, n_gaussians: int) -> _GatherIndex:
    H, W = contributions.shape
    K = contributions.top_k
    ids = contributions.ids.reshape(H * W, K).index_select(0, pixels)  # [P, K] int32, -1 = none
    weights = contributions.weights.reshape(H * W, K).index_select(0, pixels)  # [P, K]
    rows, local = _distinct_rows(ids.reshape(-1), n_gaussians)
    kept = torch.where(ids >= 0, weights, torch.zeros_like(weights)).sum(dim=1)
    return _GatherIndex(rows, local.reshape(ids.shape), weights, kept)


def _distinct_rows(ids: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``(rows [U] int64 ascending, local [M] int64)``: the distinct ids >= 0 among ``ids [M]`` (ids
    in ``-1..n-1``) and each entry's index in ``rows`` (-1 for -1), i.e. ``torch.unique`` with the
    inverse, by a marker array over the n ids when that is cheaper than sorting the M entries."""
    ids = ids.long()
    if n > 8 * ids.numel():
        valid = ids >= 0
        rows, inverse = torch.unique(ids[valid], return_inverse=True)
        return rows, torch.full_like(ids, -1).masked_scatter_(valid, inverse)
    seen = torch.zeros(n + 1, dtype=torch.int64)
    seen.index_fill_(0, ids + 1, 1)
    seen[0] = 0
    rank = torch.cumsum(seen, 0) - 1  # [n + 1] index among the distinct ids of the id one below
    return torch.nonzero(seen[1:]).reshape(-1), torch.where(ids >= 0, rank.index_select(0, ids + 1), -1)


def _render(features: Tensor, index: _GatherIndex, levels: Tensor) -> tuple[Tensor, Tensor]:
    """``(rendered [P, S, d], leaf [U, S, d])`` of `render_sampled` from a prepared `_GatherIndex`."""
    N, L, d = features.shape
    S = levels.shape[0]
    entries = (index.rows[:, None] * L + (levels - 1)[None, :]).reshape(-1)  # [U S] rows of features.view(N L, d)
    leaf = features.detach().reshape(N * L, d).index_select(0, entries).reshape(-1, S, d).requires_grad_(True)
    rendered = gather_features(leaf.reshape(-1, S * d), index.local, index.weights)  # [P, S*d]
    return rendered.reshape(-1, S, d), leaf


def render_sampled(
    features: Tensor,  # [N, L, d]
    contributions: Contributions,
    pixels: Tensor,  # [P] int64 flat y*W + x
    levels: Tensor,  # [S] int64 1-based
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gather the sampled levels' features of the pixels' contributors (DESIGN.md decision 1).

    Returns ``(rendered [P, S, d], leaf [U, S, d], rows [U], kept [P])``: ``leaf`` is a
    differentiable copy of ``features[rows][:, levels - 1]`` for the U distinct contributing
    Gaussians ``rows`` (ascending), and ``rendered`` is computed from it with `gather_features`, so
    the gradient lands on ``leaf`` only: the unsampled levels and the Gaussians that do not contribute
    get none. ``kept`` is each pixel's gathered weight ``sum_t w[p, t]``.
    """
    index = _gather_index(contributions, pixels, features.shape[0])
    rendered, leaf = _render(features, index, levels)
    return rendered, leaf, index.rows, index.kept


def _adam_update(state: FeatureState, rows: Tensor, levels: Tensor, grad: Tensor, config: FeatureConfig) -> None:
    """One Adam step on the entries ``(rows x levels)`` with gradient ``grad [U, S, d]``, in place on
    the ``[N L, d]`` views of the state (`lego.kernels.adam_rows`).

    Lazy (``sparse_adam``): only these entries move, each with its own step count. Dense: the
    gradient is scattered into a zero ``[N L, d]`` tensor and every entry takes a step.
    """
    N, L, d = state.features.shape
    entries = (rows[:, None] * L + (levels - 1)[None, :]).reshape(-1)  # [U S]
    grad = grad.reshape(-1, d)
    if not config.sparse_adam:
        grad = torch.zeros(N * L, d, dtype=grad.dtype).index_copy_(0, entries, grad)
        entries = torch.arange(N * L)
    f, m, v = (x.view(N * L, d).numpy() for x in (state.features, state.exp_avg, state.exp_avg_sq))
    adam_rows(f, m, v, state.steps.view(N * L).numpy(), entries.numpy(), grad.numpy(), config.lr, config.beta1,
              config.beta2, config.eps)


# -- one iteration ---------------------------------------------------------------------------------


@dataclass
class _Draw:
    """The random part of one iteration, with everything derived from it that does not depend on the
    features (so it can be prepared ahead, `_Prefetcher`)."""

    view: int
    batch: "PairBatch"
    gather: _GatherIndex
    pairs: PairIndex | None  # None: no pairs
    rng: Tensor  # the generator state after this draw


def _draw(generator: torch.Generator, n_levels: int, n_gaussians: int, config: FeatureConfig,
          contributions: Sequence[Contributions], supervision: Sequence["ViewSupervision"]) -> _Draw:
    """Draw a view, its levels, pixels and pair batch from `generator` and index them."""
    view = int(torch.randint(len(contributions), (1,), generator=generator))
    sup = supervision[view]
    levels = sample_levels(view_levels(sup, n_levels, config), config.levels_per_iter, generator)
    pixels = sup.sample_pixels(config.pixels_per_iter, generator, config.uniform_fraction)
    batch = sup.batch(pixels, levels, generator)
    gather = _gather_index(contributions[view], batch.pixels, n_gaussians)
    pairs = pair_index(batch, batch.pixels.shape[0], config) if batch.i.shape[0] else None
    return _Draw(view, batch, gather, pairs, generator.get_state())


def _step(state: FeatureState, config: FeatureConfig, draw: _Draw) -> None:
    """The feature-dependent part of an iteration: gather, losses, backward, Adam step."""
    levels = draw.batch.levels.long()
    rendered, leaf = _render(state.features, draw.gather, levels)
    losses = batch_losses(rendered, draw.pairs, leaf, config, draw.gather.kept >= config.l2d_min_weight)
    if losses["total"].requires_grad:
        losses["total"].backward()
        _adam_update(state, draw.gather.rows, levels, leaf.grad, config)
    state.iteration += 1
    state.last = {k: float(v.detach()) for k, v in losses.items()}


def training_step(
    state: FeatureState,
    config: FeatureConfig,
    contributions: Sequence[Contributions],  # [V] per training view
    supervision: Sequence["ViewSupervision"],  # [V] same views, same order
) -> tuple[int, Tensor, Tensor]:
    """One iteration: a view, its levels and pixels, the gathered render, the losses, an Adam step.

    Returns ``(view, levels [S], pixels [P])`` of the iteration; the loss terms are in ``state.last``.
    """
    draw = _draw(state.generator, state.n_levels, state.n_gaussians, config, contributions, supervision)
    _step(state, config, draw)
    return draw.view, draw.batch.levels.long(), draw.batch.pixels.long()


class _Prefetcher:
    """Draws the next iterations (`_draw`) on a worker thread while the current one trains.

    A draw consumes only the training generator, never the features, so iteration t + 1 can be drawn
    while iteration t runs `_step`: on two cores the sampling (numpy / torch ops that release the
    GIL) overlaps the gather, losses and Adam step. The worker draws from its own copy of the
    generator, in order; each draw carries the generator state after it, which the trainer copies
    into `FeatureState.generator`, so the results and checkpoints equal a sequential run's exactly.
    """

    def __init__(self, state: FeatureState, config: FeatureConfig, contributions: Sequence[Contributions],
                 supervision: Sequence["ViewSupervision"], count: int, depth: int = 2):
        generator = torch.Generator()
        generator.set_state(state.generator.get_state())
        self._args = (generator, state.n_levels, state.n_gaussians, config, contributions, supervision)
        self._count = count
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lego-feature-draws", daemon=True)

    def __enter__(self) -> "_Prefetcher":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        while self._thread.is_alive():  # unblock a worker waiting on a full queue
            try:
                self._queue.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()

    def _put(self, item: object) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        try:
            for _ in range(self._count):
                if self._stop.is_set():
                    return
                self._put(_draw(*self._args))
        except BaseException as exc:  # re-raised in the training thread by `next`
            self._put(exc)

    def next(self) -> _Draw:
        item = self._queue.get()
        if isinstance(item, BaseException):
            raise item
        return item


@contextlib.contextmanager
def _threads_left_for(draws: _Prefetcher | None):
    """With a prefetching worker, torch's intra-op threads leave it one core (restored afterwards):
    on 2 cores the step of the default scene takes 20.9 ms alone with 1 torch thread and 20.8 ms with
    2 (its small ops gain nothing from a second thread, which would compete with the worker's
    draws, 23 ms each)."""
    threads = torch.get_num_threads()
    if draws is not None and threads > 1:
        torch.set_num_threads(threads - 1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def check_against_rasterizer(
    features: Tensor,  # [N, D] per-Gaussian values (e.g. one level's f_k, or several levels flattened)
    gaussians: "Gaussians",
    cameras: "Cameras",
    view: int,
    contributions: Contributions,  # of `view`
    pixels: Tensor,  # [P] int64 flat y*W + x
) -> dict[str, float]:
    """Compare the gathered render of `features` with a full rasterisation of them (DESIGN.md dec. 1).

    Returns ``max_abs_error`` and ``mean_abs_error`` over the pixels and channels, and the pixels'
    ``mean_coverage`` (weight share kept by the top K): the two agree exactly when K covers every
    contributor, and the error is bounded by the dropped weight times the feature magnitude otherwise.
    """
    from lego.render.rasterize import rasterize

    W, H = cameras.size(view)
    if contributions.shape != (H, W):
        raise ConfigError(f"contributions are {contributions.shape} but view {view} is {(H, W)} (H, W)")
    values = features.detach().float()
    full = rasterize(gaussians, cameras.viewmats[view], cameras.Ks[view], W, H, colors=values,
                     background=torch.zeros(values.shape[1]), top_k=0).image.reshape(H * W, -1)[pixels]
    K = contributions.top_k
    gathered = gather_features(values, contributions.ids.reshape(H * W, K)[pixels],
                               contributions.weights.reshape(H * W, K)[pixels])
    err = (full - gathered).abs()
    return {
        "max_abs_error": float(err.max()) if err.numel() else 0.0,
        "mean_abs_error": float(err.mean()) if err.numel() else 0.0,
        "mean_coverage": float(contributions.coverage.reshape(-1)[pixels].mean()),
    }


def save_checkpoint(path: str | Path, state: FeatureState) -> None:
    """Write the state as a flat dict of tensors (atomically: a temporary file, then a rename)."""
    path = Path(path)
    tensors = {
        "features": state.features, "exp_avg": state.exp_avg, "exp_avg_sq": state.exp_avg_sq,
        "steps": state.steps, "n_levels": torch.tensor(state.n_levels),
        "iteration": torch.tensor(state.iteration), "rng": state.generator.get_state(),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(tensors, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> FeatureState:
    """Read a checkpoint written by `save_checkpoint` (``weights_only=True``: tensors only)."""
    path = Path(path)
    try:
        z = torch.load(path, weights_only=True, map_location="cpu")
        f = z["features"]
        if f.ndim != 3 or z["exp_avg"].shape != f.shape or z["exp_avg_sq"].shape != f.shape \
                or tuple(z["steps"].shape) != tuple(f.shape[:2]):
            raise RunDirError(f"checkpoint {path} holds tensors of inconsistent shapes")
        g = torch.Generator()
        g.set_state(z["rng"])
        return FeatureState(
            features=f, exp_avg=z["exp_avg"], exp_avg_sq=z["exp_avg_sq"], steps=z["steps"],
            n_levels=int(z["n_levels"]), iteration=int(z["iteration"]), generator=g,
        )
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, pickle.UnpicklingError) as exc:
        raise RunDirError(f"cannot read feature checkpoint {path}: {exc}; delete it to start afresh") from None


def _resume_state(run_dir: Path, config: FeatureConfig, n_gaussians: int, n_levels: int) -> FeatureState | None:
    ckpt, cfg_path = run_dir / CHECKPOINT_FILE, run_dir / CONFIG_FILE
    if not ckpt.exists():
        return None
    if cfg_path.exists():
        try:
            saved = json.loads(cfg_path.read_text())
        except (OSError, ValueError) as exc:
            raise RunDirError(f"cannot read {cfg_path}: {exc}") from None
        now = dataclasses.asdict(config)
        differ = sorted(k for k in set(saved) | set(now) if k not in _RESUMABLE_FIELDS and saved.get(k) != now.get(k))
        if differ:
            raise RunDirError(
                f"{run_dir} holds a feature checkpoint trained with other settings ({', '.join(differ)}): "
                f"use a new run directory or start afresh (resume=False)"
            )
    state = load_checkpoint(ckpt)
    if state.n_gaussians != n_gaussians or state.n_levels != n_levels:
        raise RunDirError(
            f"checkpoint {ckpt} is for {state.n_gaussians} Gaussians and {state.n_levels} levels, "
            f"not {n_gaussians} and {n_levels}: use a new run directory or start afresh (resume=False)"
        )
    return state


def train_features(
    contributions: Sequence[Contributions],  # [V] per training view
    supervision: Sequence["ViewSupervision"],  # [V] dense-indicator supervision of the same views
    n_gaussians: int,
    n_levels: int,  # levels in use (the level stage's count), <= config.n_levels
    config: FeatureConfig | None = None,
    *,
    run_dir: str | Path | None = None,  # checkpoints and the resolved config go here
    resume: bool = True,  # continue from run_dir's last checkpoint when there is one
    quiet: bool = False,
    gaussians: "Gaussians | None" = None,  # only for verify_every
    cameras: "Cameras | None" = None,  # only for verify_every
    prefetch: bool = True,  # draw the next iterations on a worker thread (`_Prefetcher`); same result
) -> FeatureState:
    """Train the identity feature field (Sec 3.2) for ``config.iterations`` iterations.

    With a ``run_dir``, the resolved config is saved there as ``features_config.json`` and a
    checkpoint ``features_checkpoint.pt`` every ``checkpoint_every`` iterations and at the end; a
    later call with ``resume=True`` continues from it (settings other than ``iterations``,
    ``checkpoint_every`` and ``verify_every`` must match). Progress is a rich bar on stderr. The
    result is that of calling `training_step` ``config.iterations`` times, with or without `prefetch`.
    """
    config = config or FeatureConfig()
    config.validate()
    if len(contributions) == 0 or len(contributions) != len(supervision):
        raise ConfigError(
            f"feature training needs one supervision per view: {len(contributions)} contributions, "
            f"{len(supervision)} supervisions"
        )
    for v, (c, s) in enumerate(zip(contributions, supervision)):
        if c.shape != (s.height, s.width):
            raise ConfigError(f"view {v}: contributions are {c.shape} (H, W) but its supervision is "
                              f"{(s.height, s.width)}")
    if config.verify_every and (gaussians is None or cameras is None):
        raise ConfigError("verify_every needs the Gaussians and the cameras of the training views")
    run_dir = Path(run_dir) if run_dir is not None else None
    state = _resume_state(run_dir, config, n_gaussians, n_levels) if (run_dir and resume) else None
    if state is None:
        state = init_state(n_gaussians, n_levels, config)
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / CONFIG_FILE).write_text(json.dumps(dataclasses.asdict(config), indent=1))

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("features"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"), console=Console(stderr=True), disable=quiet, transient=False,
    )
    remaining = max(config.iterations - state.iteration, 0)
    draws = _Prefetcher(state, config, contributions, supervision, remaining) if prefetch else None
    with progress, (draws or contextlib.nullcontext()), _threads_left_for(draws):
        task = progress.add_task("features", total=config.iterations, completed=state.iteration, info="")
        while state.iteration < config.iterations:
            if draws is not None:
                draw = draws.next()
                state.generator.set_state(draw.rng)  # the worker drew from its own copy of the generator
            else:
                draw = _draw(state.generator, state.n_levels, state.n_gaussians, config, contributions, supervision)
            _step(state, config, draw)
            if config.verify_every and state.iteration % config.verify_every == 0:
                view, levels = draw.view, draw.batch.levels.long()
                values = state.features[:, levels - 1].reshape(state.n_gaussians, -1)
                check = check_against_rasterizer(values, gaussians, cameras, view, contributions[view],
                                                 draw.batch.pixels.long())
                state.checks.append({"iteration": state.iteration, "view": view, **check})
                if not quiet:
                    progress.console.print(f"gathered vs rasterised at iteration {state.iteration}: {check}")
            if run_dir is not None and config.checkpoint_every and state.iteration % config.checkpoint_every == 0:
                save_checkpoint(run_dir / CHECKPOINT_FILE, state)
            if state.iteration % 50 == 0 or state.iteration == config.iterations:
                last = state.last
                progress.update(task, completed=state.iteration,
                                info=f"loss {last['total']:.4f} (contrast {last['contrast']:+.4f})")
        progress.update(task, completed=state.iteration)
    if run_dir is not None:
        save_checkpoint(run_dir / CHECKPOINT_FILE, state)
    return state
