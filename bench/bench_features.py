"""Benchmark: identity feature training (lego.features) on the synthetic default scene.

Speed: the time of one iteration with features gathered through the precomputed top-K
contributions (DESIGN.md decision 1), alone and inside the training loop (which draws the next
iterations on a worker thread, `lego.features._Prefetcher`), and of the same iteration with features
rendered by a full rasterisation (`lego.render.rasterize.rasterize(colors=...)`, forward and
backward), their ratios, and the wall time of a whole training run. With ``--sweep``, the settings the paper leaves open
(loss weights, learning rate, lazy vs dense Adam, the L_2d pixel rule) are each trained and scored
by the mean per-level 3D mIoU (`lego.eval.segments.score_tree`).

    python bench/bench_features.py                      # tabletop, seed 0, a 10k-iteration run
    python bench/bench_features.py --quick              # tiny scene, 300 iterations
    python bench/bench_features.py --scene DIR --sweep --iterations 3000
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

SWEEP: dict[str, dict] = {
    "default": {},
    "w_pos=0.1": {"w_pos": 0.1},
    "w_pos=3": {"w_pos": 3.0},
    "w_norm=0.1": {"w_3d": 0.1, "w_2d": 0.1},
    "w_norm=3": {"w_3d": 3.0, "w_2d": 3.0},
    "lr=0.003": {"lr": 0.003},
    "lr=0.03": {"lr": 0.03},
    "dense_adam": {"sparse_adam": False},
    "l2d_all_pixels": {"l2d_min_weight": 0.0},
}


def rasterized_step(state, config, inputs, generator: torch.Generator) -> None:
    """The iteration of `lego.features.training_step` with F from a full rasterisation (timing only)."""
    from lego.feature_losses import feature_losses
    from lego.features import render_sampled, sample_levels, view_levels
    from lego.render.rasterize import rasterize

    cams, g = inputs.record.cameras, inputs.record.gaussians
    view = int(torch.randint(len(inputs.contributions), (1,), generator=generator))
    sup = inputs.supervision(config)[view]
    levels = sample_levels(view_levels(sup, state.n_levels, config), config.levels_per_iter, generator)
    batch = sup.batch(sup.sample_pixels(config.pixels_per_iter, generator, config.uniform_fraction), levels, generator)
    S, d = levels.shape[0], state.features.shape[2]
    values = state.features[:, levels - 1].reshape(len(g), S * d).clone().requires_grad_(True)  # [N, S*d]
    W, H = cams.size(view)
    image = rasterize(g, cams.viewmats[view], cams.Ks[view], W, H, colors=values,
                      background=torch.zeros(S * d), backend="torch").image  # [H, W, S*d]
    rendered = image.reshape(H * W, S, d)[batch.pixels]
    _, _, rows, kept = render_sampled(state.features, inputs.contributions[view], batch.pixels, levels)
    primitive = values.reshape(len(g), S, d)[rows]
    losses = feature_losses(rendered, batch, primitive, config, kept >= config.l2d_min_weight)
    losses["total"].backward()


def timed(fn, repeats: int) -> tuple[float, float]:
    """(wall, CPU) seconds per call: on a shared machine the process CPU time is the steadier figure."""
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats, (time.process_time() - c0) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, help="a `lego synth` scene (default: synthesise tabletop seed 0)")
    parser.add_argument("--quick", action="store_true", help="tiny scene, short run")
    parser.add_argument("--iterations", type=int, default=None, help="iterations of the training run(s)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--sweep", action="store_true", help="train and score each setting of SWEEP")
    parser.add_argument("--speed-only", action="store_true", help="only the per-iteration timings")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from lego.eval.segments import load_segment_inputs, run_segmentation, score_tree
    from lego.config import FeatureConfig
    from lego.features import init_state, sample_levels, train_features, training_step, view_levels

    scene = args.scene
    if scene is None:
        from lego.synthetic import synthesize

        scene = Path(tempfile.mkdtemp()) / "scene"
        synthesize(scene, "tiny" if args.quick else "tabletop", 0, quiet=True)
    iterations = args.iterations or (300 if args.quick else 10_000)
    inputs = load_segment_inputs(scene, quiet=True)
    N = len(inputs.record.gaussians)
    H, W = inputs.contributions[0].shape
    print(f"scene {scene}: {N:,} Gaussians, {len(inputs.contributions)} views of {W}x{H}, {inputs.n_levels} levels, "
          f"torch threads {torch.get_num_threads()}")

    config = FeatureConfig()
    sups = inputs.supervision(config)
    state = init_state(N, inputs.n_levels, config)
    repeats = 20 if args.quick else 100
    gathered = timed(lambda: training_step(state, config, inputs.contributions, sups), repeats)
    g = torch.Generator().manual_seed(1)

    def supervision_only():
        v = int(torch.randint(len(sups), (1,), generator=g))
        sup = sups[v]
        sup.batch(sup.sample_pixels(config.pixels_per_iter, g, config.uniform_fraction),
                  sample_levels(view_levels(sup, inputs.n_levels, config), config.levels_per_iter, g), g)

    supervision = timed(supervision_only, repeats)
    loop_config = dataclasses.replace(config, iterations=repeats * 3)
    loop = timed(lambda: train_features(inputs.contributions, sups, N, inputs.n_levels, loop_config,
                                        quiet=True), 1)
    loop = (loop[0] / loop_config.iterations, loop[1] / loop_config.iterations)
    raster_state = init_state(N, inputs.n_levels, config)
    rasterized = timed(lambda: rasterized_step(raster_state, config, inputs, g), 2 if args.quick else 5)
    print("per iteration                  wall ms    CPU ms")
    print(f"gathered top-K, one step      {gathered[0] * 1e3:8.1f}  {gathered[1] * 1e3:8.1f}")
    print(f"  of which pixel + pair sampling {supervision[0] * 1e3:5.1f}  {supervision[1] * 1e3:8.1f}")
    print(f"gathered, training loop       {loop[0] * 1e3:8.1f}  {loop[1] * 1e3:8.1f}   (next draws prefetched)")
    print(f"full rasterisation, one step  {rasterized[0] * 1e3:8.1f}  {rasterized[1] * 1e3:8.1f}")
    print(f"ratio rasterised / step       {rasterized[0] / gathered[0]:8.1f}x {rasterized[1] / gathered[1]:8.1f}x")
    print(f"ratio rasterised / loop       {rasterized[0] / loop[0]:8.1f}x {rasterized[1] / loop[1]:8.1f}x")
    print(f"projected {iterations} iterations: {loop[0] * iterations / 60:.1f} min wall "
          f"({loop[1] * iterations / 60:.1f} min CPU) in the loop, {rasterized[0] * iterations / 60:.1f} min rasterised")
    if args.speed_only:
        return

    rows = SWEEP if args.sweep else {"default": {}}
    print(f"{'setting':16s} {'train s':>8s} {'mean 3D':>8s} {'mean 2D':>8s} {'per-level 3D mIoU'}")
    for name, changes in rows.items():
        cfg = dataclasses.replace(config, iterations=iterations, **changes)
        run = run_segmentation(inputs, cfg, quiet=True)
        m = score_tree(run.tree, inputs.truth, run.include, inputs.contributions)
        levels = " ".join(f"{s.miou3d:.3f}" for s in m.levels)
        print(f"{name:16s} {run.seconds['features']:8.1f} {m.mean_miou3d:8.3f} {m.mean_miou2d:8.3f} {levels}", flush=True)


if __name__ == "__main__":
    main()
