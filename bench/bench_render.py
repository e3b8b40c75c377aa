"""Benchmark of the torch reference rasterizer: one 256x256 view of a plausible random scene.

For 10k and 100k Gaussians: forward with top-16 contributions (no autograd), forward + backward of
the RGB image (autograd through means, quats, scales, opacities, SH; checkpointed chunks), and the
peak memory of each, measured in a fresh subprocess per case (peak RSS growth over the RSS before
rendering, from ``getrusage`` / ``/proc/self/status``, in a second subprocess that runs with
``MALLOC_MMAP_THRESHOLD_=65536`` so that freed work tensors go back to the system and the RSS peak
tracks live memory rather than glibc's retained heap; that setting costs time, so timings come from
the first subprocess, with the default allocator). Also reported: Gaussians in view, tile
intersections, and how much of each pixel's weight the top 16 keep.

The scene: Gaussians on the surfaces of a ground plane and five spheres (flattened along the surface
normal, spacing-sized), SH degree 3 with small view-dependent terms, opacities around 0.7, seen from
3.5 units with a 60 degree field of view. Target (issue 4): forward with top-16 at 100k <= 2 s on 2 cores.

    python bench/bench_render.py            # 3 repeats, plus a chunk-size sweep at 100k
    python bench/bench_render.py --quick    # 1 repeat, no sweep

On a shared, oversubscribed machine GNU OpenMP's spinning worker threads slow every torch op several
times over; ``OMP_WAIT_POLICY=PASSIVE`` avoids that (the header prints the policy in use). The CPU
seconds column (process CPU time, all threads) is less sensitive to other load than wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

W = H = 256
TOP_K = 16


def make_scene(n: int, seed: int = 0):
    import torch

    from lego.scene.cameras import look_at
    from lego.scene.gaussians import Gaussians

    gen = torch.Generator().manual_seed(seed)
    n_ground = int(0.4 * n)
    ground = torch.cat([torch.rand(n_ground, 2, generator=gen) * 4 - 2, torch.zeros(n_ground, 1)], 1)
    normals = [torch.tensor([0.0, 0.0, 1.0]).expand(n_ground, 3)]
    centres = torch.tensor([[0.0, 0.0, 0.5], [-1.0, 0.6, 0.35], [0.9, -0.5, 0.3], [0.8, 0.9, 0.4], [-0.7, -0.8, 0.25]])
    radii = centres[:, 2]
    which = torch.randint(0, len(centres), (n - n_ground,), generator=gen)
    d = torch.randn(n - n_ground, 3, generator=gen)
    d = d / d.norm(dim=-1, keepdim=True)
    spheres = centres[which] + radii[which, None] * d
    means = torch.cat([ground, spheres])
    normals = torch.cat([normals[0], d])
    area = 16.0 + float((4 * math.pi * radii**2).sum())
    spacing = math.sqrt(area / n)
    scales = torch.exp(torch.randn(n, 3, generator=gen) * 0.2) * spacing * 0.8
    scales[:, 2] *= 0.2  # thin along the local z axis, which the rotation turns onto the normal
    z = torch.tensor([0.0, 0.0, 1.0])
    axis = torch.linalg.cross(z.expand(n, 3), normals)
    s = axis.norm(dim=-1, keepdim=True)
    c = (normals * z).sum(-1, keepdim=True)
    half = torch.atan2(s, c) / 2
    axis = torch.where(s > 1e-8, axis / s.clamp_min(1e-8), torch.tensor([1.0, 0.0, 0.0]))
    quats = torch.cat([torch.cos(half), axis * torch.sin(half)], -1)
    opac = torch.sigmoid(torch.randn(n, generator=gen) + 1.0)
    sh = torch.randn(n, 16, 3, generator=gen) * 0.05
    sh[:, 0] = torch.randn(n, 3, generator=gen) * 0.8
    g = Gaussians(means, quats, scales, opac, sh)
    viewmat = look_at(torch.tensor([0.0, -3.0, 1.8]), torch.tensor([0.0, 0.0, 0.3]))
    f = 0.5 * W / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return g, viewmat, K


def _rss_kb() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def worker(n: int, mode: str, repeats: int, chunk: int) -> dict:
    """One case in this process: timings (median of `repeats`, after one warm-up) and peak memory."""
    import torch

    from lego.render import torch_rasterizer as tr
    from lego.render.rasterize import rasterize

    g, vm, K = make_scene(n)
    out = {"n": n, "mode": mode, "chunk_elements": chunk, "threads": torch.get_num_threads()}
    before = _rss_kb()
    times, cpu = [], []
    for _ in range(repeats + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        if mode == "forward":
            with torch.no_grad():
                r = rasterize(g, vm, K, W, H, top_k=TOP_K, backend="torch", chunk_elements=chunk)
        else:
            params = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.scales, g.opacities, g.sh)]
            r = rasterize(type(g)(*params), vm, K, W, H, backend="torch", chunk_elements=chunk)
            r.image.sum().backward()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    timed = (times[1:] or times, cpu[1:] or cpu)  # repeats = 0: the memory run, one call
    out["seconds"] = sorted(timed[0])[len(timed[0]) // 2]
    out["cpu_seconds"] = sorted(timed[1])[len(timed[1]) // 2]
    out["first_call_seconds"] = times[0]
    out["peak_rss_growth_mb"] = max(0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    if mode == "forward":
        proj = tr.project_gaussians(g.means, g.quats, g.scales, vm, K, W, H)
        b = tr.bin_tiles(proj, W, H)
        c = r.contributions()
        covered = c.alpha > 0.05
        out.update(visible=len(proj.ids), intersections=len(b.gauss), mean_alpha=float(c.alpha.mean()),
                   coverage_mean=float(c.coverage[covered].mean()), coverage_p01=float(c.coverage[covered].quantile(0.01)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repeat per case, no chunk-size sweep")
    ap.add_argument("--worker", nargs=4, metavar=("N", "MODE", "REPEATS", "CHUNK"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        n, mode, repeats, chunk = args.worker
        print(json.dumps(worker(int(n), mode, int(repeats), int(chunk))))
        return

    from lego.render.torch_rasterizer import DEFAULT_CHUNK_ELEMENTS

    repeats = 1 if args.quick else 3
    cases = [(n, mode, DEFAULT_CHUNK_ELEMENTS) for n in (10_000, 100_000) for mode in ("forward", "fwd+bwd")]
    if not args.quick:
        cases += [(100_000, mode, chunk) for chunk in (2**20, 2**24) for mode in ("forward", "fwd+bwd")]
    rows = []
    for n, mode, chunk in cases:
        def run(reps: int, env: dict) -> dict:
            proc = subprocess.run([sys.executable, __file__, "--worker", str(n), mode, str(reps), str(chunk)],
                                  capture_output=True, text=True, check=True, env=env)
            return json.loads(proc.stdout.strip().splitlines()[-1])

        r = run(repeats, dict(os.environ))
        r["peak_rss_growth_mb"] = run(0, {"MALLOC_MMAP_THRESHOLD_": "65536", **os.environ})["peak_rss_growth_mb"]
        rows.append(r)
        print(f"  done: {n} {mode} chunk={chunk}: {r['seconds']:.3f} s", file=sys.stderr)

    print(f"\nrasterize, one {W}x{H} view, torch backend, {rows[0]['threads']} threads, median of {repeats}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, load average {os.getloadavg()[0]:.1f}")
    print(f"{'gaussians':>10} {'pass':>8} {'chunk':>9} {'seconds':>8} {'cpu s':>6} {'1st call':>8} {'peak MB':>8} "
          f"{'visible':>8} {'isects':>8} {'alpha':>6} {'top16 cov':>9} {'cov p01':>7}")
    for r in rows:
        extra = (f"{r['visible']:>8} {r['intersections']:>8} {r['mean_alpha']:>6.3f} {r['coverage_mean']:>9.4f} "
                 f"{r['coverage_p01']:>7.3f}" if r["mode"] == "forward" else "")
        print(f"{r['n']:>10} {r['mode']:>8} {'2^' + str(int(math.log2(r['chunk_elements']))):>9} {r['seconds']:>8.3f} "
              f"{r['cpu_seconds']:>6.2f} {r['first_call_seconds']:>8.3f} {r['peak_rss_growth_mb']:>8.0f} {extra}")
    print("(forward = no autograd, top-16 contributions; fwd+bwd = RGB image, .sum().backward(); "
          "peak MB = peak RSS growth during the renders; top16 cov = share of pixel weight in the top 16, "
          "mean and 1st percentile over pixels with alpha > 0.05)")


if __name__ == "__main__":
    main()
