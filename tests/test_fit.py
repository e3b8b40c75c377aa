"""`lego.fit` (RGB 3DGS training) and `lego fit`, on tiny scenes made here, plus a tiny real-data run.

The tiny scene: a known field of 40 Gaussians rendered by the torch rasterizer into 8 RGBA views of
32x32 px, written as a Blender `transforms_train.json` scene that `load_scene` reads.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from _support import shared_data
from lego.config import FitConfig
from lego.errors import ConfigError, ImageError, SceneError
from lego.fit import (
    accumulate_grad, activate, densify, evaluate_views, fit_gaussians, initial_gaussians,
    make_optimizer, new_stats, photometric_loss, prune, psnr, raw_parameters, reset_opacity, sample_views,
    split_views, ssim,
)
from lego.render.rasterize import rasterize
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.scene.loaders import load_scene
from lego.scene.ply import read_ply
from lego_cli.lego import app

GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes
SIZE, FOCAL = 32, 40.0
runner = CliRunner()


def _field(n: int = 40) -> Gaussians:
    gen = torch.Generator().manual_seed(1)
    d = torch.randn(n, 3, generator=gen)
    means = 0.5 * d / d.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=gen) ** (1 / 3)
    quats = torch.randn(n, 4, generator=gen)
    return Gaussians(means, quats / quats.norm(dim=-1, keepdim=True),
                     0.08 + 0.08 * torch.rand(n, 3, generator=gen), torch.full((n,), 0.8),
                     rgb_to_sh_dc(torch.rand(n, 1, 3, generator=gen)))


def _viewmats() -> list[torch.Tensor]:
    out = []
    for i in range(8):
        a = 2 * math.pi * i / 8
        eye = torch.tensor([3.0 * math.cos(a), 3.0 * math.sin(a), 1.0 if i % 2 else -0.6])
        out.append(look_at(eye, torch.zeros(3)))
    return out


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    """A Blender scene of the known field: RGBA PNGs (straight alpha) and transforms_train.json."""
    root = tmp_path_factory.mktemp("tiny")
    (root / "train").mkdir()
    g = _field()
    K = torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1.0]])
    frames = []
    for i, vm in enumerate(_viewmats()):
        with torch.no_grad():
            r = rasterize(g, vm, K, SIZE, SIZE, backend="torch")  # over black: premultiplied colour
        alpha = r.alpha.clamp(1e-6, 1)[..., None]
        rgba = torch.cat([(r.image / alpha).clamp(0, 1), r.alpha[..., None]], -1).numpy()
        Image.fromarray(np.round(rgba * 255).astype(np.uint8), "RGBA").save(root / "train" / f"r_{i}.png")
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": (np.linalg.inv(vm.double().numpy()) @ GL).tolist()})
    angle = 2 * math.atan(SIZE / (2 * FOCAL))
    (root / "transforms_train.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    return root


def _tiny_config(**kw) -> FitConfig:
    base = dict(iterations=120, init_points=150, densify_from=40, densify_every=20, max_gaussians=400,
                device="cpu", backend="torch", seed=0)
    return FitConfig(**{**base, **kw})


# --- losses ---------------------------------------------------------------------------------------------


def test_ssim_is_one_for_identical_images_and_drops_with_noise():
    gen = torch.Generator().manual_seed(0)
    img = torch.rand(24, 20, 3, generator=gen)
    assert float(ssim(img, img)) == pytest.approx(1.0, abs=1e-6)
    scores = [float(ssim(img, (img + s * torch.randn(img.shape, generator=gen)).clamp(0, 1))) for s in (0.05, 0.2, 0.5)]
    assert 1.0 > scores[0] > scores[1] > scores[2]
    with pytest.raises(ConfigError, match="same shape"):
        ssim(img, img[:10])


def _window_mass(n: int) -> np.ndarray:
    """[n] share of the 11-tap, sigma 1.5 Gaussian window that falls inside an n-pixel line at each pixel."""
    taps = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    taps /= taps.sum()
    return np.array([sum(taps[k] for k in range(11) if 0 <= i + k - 5 < n) for i in range(n)])


def test_photometric_loss_on_a_hand_made_case():
    # Constant images a and b, zero padded: with m the window's mass inside the image, the local
    # statistics are mu = a m, var = a^2 m (1 - m), cov = a b m (1 - m), so SSIM has a closed form.
    a, b, H, W = 0.5, 0.25, 13, 16
    m = _window_mass(H)[:, None] * _window_mass(W)[None, :]
    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b, v = a * m, b * m, m * (1 - m)
    s_map = ((2 * mu_a * mu_b + c1) * (2 * a * b * v + c2)) / ((mu_a**2 + mu_b**2 + c1) * ((a * a + b * b) * v + c2))
    x, y = torch.full((H, W, 3), a), torch.full((H, W, 3), b)
    assert float(ssim(x, y)) == pytest.approx(float(s_map.mean()), rel=1e-5)
    assert float(photometric_loss(x, y, 0.2)) == pytest.approx(0.8 * 0.25 + 0.2 * (1 - float(s_map.mean())), rel=1e-5)
    assert float(photometric_loss(x, y, 0.0)) == pytest.approx(0.25)
    assert float(photometric_loss(x, x, 0.2)) == pytest.approx(0.0, abs=1e-6)
    assert psnr(x, y) == pytest.approx(-10 * math.log10(0.0625))


# --- configuration --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, match", [
    (dict(iterations=0), "iterations"), (dict(sh_degree=4), "sh_degree"), (dict(lambda_dssim=1.5), "lambda_dssim"),
    (dict(lr_means=float("nan")), "lr_means"), (dict(background="green"), "background"),
    (dict(backend="cuda"), "backend"), (dict(max_gaussians=0), "max_gaussians"), (dict(split_scale=1.0), "split_scale"),
    (dict(holdout=1), "holdout"), (dict(holdout=-2), "holdout"), (dict(eval_views=-1), "eval_views"),
    (dict(eval_every=-5), "eval_every"), (dict(eval_train=1), "eval_train"), (dict(max_seconds=0), "max_seconds"),
    (dict(max_seconds=float("inf")), "max_seconds"),
])
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**kw)


def test_config_defaults_follow_the_paper():
    c = FitConfig()
    assert (c.lambda_dssim, c.lr_means, c.lr_means_final, c.lr_sh_dc, c.lr_sh_rest) == (0.2, 1.6e-4, 1.6e-6, 2.5e-3, 1.25e-4)
    assert (c.lr_opacity, c.lr_scales, c.lr_quats, c.grad_threshold, c.prune_opacity) == (0.05, 5e-3, 1e-3, 2e-4, 0.005)
    assert (c.densify_every, c.opacity_reset_every, c.sh_every, c.sh_degree) == (100, 3000, 1000, 3)
    assert c.densify_stop == c.iterations // 2


# --- the positional-gradient hook and density control ---------------------------------------------------


def test_means2d_gradient_is_the_pixel_gradient_of_the_mean():
    # One isotropic Gaussian on the optical axis of a camera whose axes are the world's: moving its mean
    # by dx moves its pixel mean by fx dx / z and leaves the 2D covariance unchanged to first order.
    z = 2.0
    g = Gaussians(torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1),
                  torch.tensor([0.7]), rgb_to_sh_dc(torch.tensor([[[0.9, 0.3, 0.1]]])))
    params = raw_parameters(g)
    K = torch.tensor([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1.0]])
    target = torch.zeros(SIZE, SIZE, 3)
    target[:, : SIZE // 2 + 3] = 1.0  # asymmetric, so the gradient along x is not zero
    out = rasterize(activate(params), torch.eye(4), K, SIZE, SIZE, retain_means2d=True, backend="torch")
    (out.image - target).abs().mean().backward()
    ids, grad2d = out.means2d_grad()
    assert ids.tolist() == [0] and abs(float(grad2d[0, 0])) > 1e-6
    assert float(params["means"].grad[0, 0]) == pytest.approx(float(grad2d[0, 0]) * FOCAL / z, rel=1e-4)
    stats = new_stats(1)
    accumulate_grad(stats, out, SIZE, SIZE)
    assert float(stats["count"][0]) == 1
    assert float(stats["grad2d"][0]) == pytest.approx(float((grad2d[0] * SIZE / 2).norm()), rel=1e-6)
    with pytest.raises(ConfigError, match="retain_means2d"):
        rasterize(activate(params), torch.eye(4), K, SIZE, SIZE, backend="torch").means2d_grad()
    with pytest.raises(ConfigError, match="require grad"):
        rasterize(g, torch.eye(4), K, SIZE, SIZE, backend="torch", retain_means2d=True)


def _four(opacities=(0.5, 0.5, 0.5, 0.5)) -> Gaussians:
    """Gaussians 0, 1 small (0.005) and 2, 3 large (0.05) at x = 0, 1, 2, 3."""
    n = 4
    means = torch.tensor([[float(i), 0.0, 0.0] for i in range(n)])
    scales = torch.tensor([[0.005] * 3, [0.005] * 3, [0.05, 0.02, 0.02], [0.05] * 3])
    quats = torch.tensor([[1.0, 0, 0, 0]] * n)
    return Gaussians(means, quats, scales, torch.tensor(opacities), torch.zeros(n, 4, 3))


def _optimised(g: Gaussians, config: FitConfig):
    params = raw_parameters(g)
    opt = make_optimizer(params, config, extent=1.0)
    sum(p.sum() for p in params.values()).backward()  # one step, so every parameter has Adam moments
    opt.step()
    opt.zero_grad(set_to_none=True)
    return params, opt


def test_densify_clones_small_and_splits_large_gaussians_with_high_gradient():
    config = FitConfig(percent_dense=0.01, grad_threshold=2e-4)
    params, opt = _optimised(_four(), config)
    before = {k: v.detach().clone() for k, v in params.items()}
    stats = new_stats(4)
    stats["grad2d"][:] = torch.tensor([6e-4, 1e-4, 9e-4, 1e-5])  # summed over 3 views: 2e-4, 3.3e-5, 3e-4, ...
    stats["count"][:] = 3.0
    cloned, split = densify(params, opt, stats, 1.0, config, torch.Generator().manual_seed(0))
    assert (cloned, split) == (1, 1)
    means = params["means"].detach()
    assert len(means) == 6  # 4 - 1 split parent + 1 clone + 2 children
    assert torch.equal(means[:3], before["means"][[0, 1, 3]])  # kept rows in order, the split parent gone
    assert torch.equal(means[3], before["means"][0])  # the clone
    children = means[4:]
    assert ((children - before["means"][2]).norm(dim=-1) < 0.3).all()  # drawn from the parent's Gaussian
    assert torch.allclose(params["log_scales"][4:], (before["log_scales"][2] - math.log(1.6)).expand(2, 3))
    state = opt.state[params["means"]]
    assert state["exp_avg"].shape == (6, 3) and torch.count_nonzero(state["exp_avg"][3:]) == 0
    assert torch.count_nonzero(state["exp_avg"][:3]) > 0  # kept rows keep their moments
    assert all(opt.param_groups[i]["params"][0] is params[g["name"]] for i, g in enumerate(opt.param_groups))
    assert float(stats["grad2d"].abs().sum()) == 0 and stats["count"].shape == (6,)


def test_densify_respects_max_gaussians_by_gradient():
    config = FitConfig(max_gaussians=5)
    params, opt = _optimised(_four(), config)
    stats = new_stats(4)
    stats["grad2d"][:] = torch.tensor([1e-3, 2e-3, 3e-3, 0.0])
    stats["count"][:] = 1.0
    assert densify(params, opt, stats, 1.0, config, torch.Generator().manual_seed(0)) == (0, 1)  # only the highest
    assert len(params["means"]) == 5


def test_prune_removes_transparent_and_oversized_gaussians():
    config = FitConfig(prune_opacity=0.005, prune_scale=0.1)
    params, opt = _optimised(_four(opacities=(0.9, 0.001, 0.6, 0.5)), config)
    stats = new_stats(4)
    assert prune(params, opt, stats, 1.0, config, prune_large=False) == 1
    assert params["means"][:, 0].round().tolist() == [0.0, 2.0, 3.0]  # (the Adam step moved them by 1.6e-4)
    assert prune(params, opt, stats, 0.4, config, prune_large=True) == 2  # 0.05 > 0.1 x 0.4
    assert params["means"][:, 0].round().tolist() == [0.0]
    assert opt.state[params["means"]]["exp_avg"].shape == (1, 3) and stats["count"].shape == (1,)


def test_reset_opacity_clamps_and_zeroes_moments():
    config = FitConfig(reset_opacity_to=0.01)
    params, opt = _optimised(_four(opacities=(0.9, 0.001, 0.6, 0.5)), config)
    before = torch.sigmoid(params["logit_opacities"].detach())
    reset_opacity(params, opt, config)
    o = torch.sigmoid(params["logit_opacities"].detach())
    assert torch.allclose(o, before.clamp_max(0.01), atol=1e-7) and float(o[1]) < 0.002
    assert torch.count_nonzero(opt.state[params["logit_opacities"]]["exp_avg"]) == 0


# --- fitting --------------------------------------------------------------------------------------------


def test_fit_from_random_init_raises_the_training_psnr(tiny_scene):
    record = load_scene(tiny_scene)
    assert record.points is None and record.background == (1.0, 1.0, 1.0)
    config = _tiny_config(holdout=0, eval_train=True)
    start, how = initial_gaussians(record, config, torch.Generator().manual_seed(config.seed))
    assert how == "random" and len(start) == 150
    _, psnr0 = evaluate_views(start, record, backend="torch")
    fitted, report = fit_gaussians(record, config, quiet=True)
    assert report.init == "random" and report.iterations == 120 and report.views == 8
    assert report.gaussians == len(fitted) and 0 < len(fitted) <= config.max_gaussians
    assert report.train_psnr == pytest.approx(evaluate_views(fitted, record, backend="torch")[1], abs=1e-4)
    # measured +14 to +15 dB over seeds 0-3; with every learning rate at 1e-12 it gains 1.3 dB
    assert report.train_psnr > psnr0 + 8.0, (psnr0, report.train_psnr)
    assert report.eval_psnr is None and report.held_out == 0 and report.stopped == "iterations"
    again, report2 = fit_gaussians(record, config, quiet=True)
    assert torch.equal(again.means, fitted.means) and report2.train_psnr == report.train_psnr  # seeded


def test_split_and_sample_views():
    assert split_views(10, 0) == (list(range(10)), [])
    assert split_views(10, 4) == ([1, 2, 3, 5, 6, 7, 9], [0, 4, 8])
    assert split_views(100, 8)[1] == list(range(0, 100, 8)) and len(split_views(100, 8)[0]) == 87
    with pytest.raises(SceneError, match="holdout 0"):
        split_views(1, 8)
    held = list(range(0, 100, 8))  # 13 views
    assert sample_views(held, 4) == [0, 32, 64, 96]
    assert sample_views(held, 1) == [0] and sample_views(held, 0) == [] and sample_views([], 3) == []
    assert sample_views([8, 16], 5) == [8, 16]


def test_fit_trains_on_the_held_in_views_and_evaluates_a_sample(tiny_scene, tmp_path):
    # Training never reads a held-out view: view 0 (held out at holdout 8), made unreadable once the
    # scene is loaded, is only read to evaluate it.
    root = tmp_path / "broken"
    shutil.copytree(tiny_scene, root)
    broken = load_scene(root)
    (root / "train" / "r_0.png").write_bytes(b"not a png")
    _, report = fit_gaussians(broken, _tiny_config(iterations=12, eval_views=0), quiet=True)
    assert (report.views, report.held_out, report.eval_views, report.eval_psnr) == (7, 1, [], None)
    assert report.curve == [] and report.train_psnr is None and report.eval_seconds == 0.0
    with pytest.raises(ImageError, match="r_0"):
        fit_gaussians(broken, _tiny_config(iterations=2), quiet=True)

    record = load_scene(tiny_scene)
    config = _tiny_config(iterations=12, holdout=4, eval_views=1, eval_every=5)
    fitted, report = fit_gaussians(record, config, quiet=True)
    assert (report.views, report.held_out, report.eval_views) == (6, 2, [0])
    assert [p["iteration"] for p in report.curve] == [5, 10, 12]
    assert report.curve[-1]["eval_psnr"] == report.eval_psnr and report.curve[-1]["gaussians"] == len(fitted)
    assert report.eval_psnr == pytest.approx(evaluate_views(fitted, record, backend="torch", views=[0])[1], abs=1e-4)
    times = [p["train_seconds"] for p in report.curve]
    assert times == sorted(times) and times[-1] <= report.train_seconds + 1e-3
    assert report.train_psnr is None and report.eval_seconds > 0
    again, report2 = fit_gaussians(record, replace(config, eval_every=0), quiet=True)
    assert torch.equal(again.means, fitted.means) and report2.eval_psnr == report.eval_psnr  # evaluation changes nothing


def test_fit_stops_when_its_time_budget_runs_out(tiny_scene):
    record = load_scene(tiny_scene)
    _, report = fit_gaussians(record, _tiny_config(iterations=500, max_seconds=1e-6, eval_every=100), quiet=True)
    assert (report.iterations, report.stopped) == (1, "max_seconds")
    assert [p["iteration"] for p in report.curve] == [1] and report.eval_psnr == report.curve[0]["eval_psnr"]


# --- CLI ------------------------------------------------------------------------------------------------


def test_cli_fit_writes_a_ply_that_round_trips(tiny_scene, tmp_path):
    out = tmp_path / "field.ply"
    args = ["fit", str(tiny_scene), "--out", str(out), "--iterations", "4", "--downscale", "2", "--sh-degree", "1",
            "--backend", "torch", "--seed", "3"]
    r = runner.invoke(app, [*args, "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["out"] == str(out) and info["iterations"] == 4 and info["downscale"] == 2
    assert info["image_size"] == [SIZE // 2, SIZE // 2] and info["backend"] == "torch"
    g = read_ply(out)
    assert len(g) == info["gaussians"] and g.sh_degree == 1
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind
    r = runner.invoke(app, [*args, "--quiet"])  # exists, no --overwrite
    assert r.exit_code == 2 and "Error:" in r.stderr and "--overwrite" in r.stderr
    assert "Traceback" not in r.output
    assert read_ply(out).means.shape == g.means.shape
    r = runner.invoke(app, [*args, "--overwrite", "--quiet"])
    assert r.exit_code == 0, r.output


def test_cli_fit_evaluates_a_held_out_sample_and_prints_results_on_stdout(tiny_scene, tmp_path):
    out = tmp_path / "field.ply"
    base = ["fit", str(tiny_scene), "--out", str(out), "--iterations", "6", "--sh-degree", "0", "--backend", "torch"]
    r = runner.invoke(app, [*base, "--holdout", "4", "--eval-views", "2", "--eval-every", "3", "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert (info["views"], info["held_out"], info["eval_views"]) == (6, 2, [0, 4])
    assert [p["iteration"] for p in info["curve"]] == [3, 6] and info["eval_psnr"] == info["curve"][-1]["eval_psnr"]
    assert info["train_psnr"] is None and info["stopped"] == "iterations" and info["seconds_per_iteration"] > 0
    assert "held-out PSNR" in r.stderr  # the curve's progress lines
    r = runner.invoke(app, [*base, "--overwrite", "--eval-train", "--quiet"])
    assert r.exit_code == 0, r.output
    assert r.stderr == "" and "held-out PSNR" in r.stdout and "views 0 (1 held out)" in r.stdout
    assert "training-view PSNR" in r.stdout
    r = runner.invoke(app, [*base, "--overwrite", "--eval-views", "0", "--holdout", "0", "--max-minutes", "1e-9",
                            "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert (info["views"], info["eval_psnr"], info["iterations"], info["stopped"]) == (8, None, 1, "max_seconds")


@pytest.mark.parametrize("extra, match", [
    (["--iterations", "0"], "iterations"), (["--sh-degree", "5"], "sh_degree"), (["--backend", "vulkan"], "backend"),
    (["--downscale", "0"], "downscale"), (["--holdout", "1"], "holdout"), (["--eval-views", "-1"], "eval_views"),
    (["--eval-every", "-1"], "eval_every"), (["--max-minutes", "0"], "max-minutes"),
])
def test_cli_fit_rejects_bad_values_and_writes_nothing(tiny_scene, tmp_path, extra, match):
    out = tmp_path / "field.ply"
    r = runner.invoke(app, ["fit", str(tiny_scene), "--out", str(out), "--quiet", *extra])
    assert r.exit_code == 2 and match in r.stderr and r.stderr.startswith("Error:"), r.output
    assert "Traceback" not in r.output and not out.exists()


def test_cli_fit_rejects_a_missing_scene_and_a_non_ply_output(tmp_path):
    r = runner.invoke(app, ["fit", str(tmp_path / "nope"), "--out", str(tmp_path / "f.ply"), "--quiet"])
    assert r.exit_code == 2 and "scene not found" in r.stderr and "Traceback" not in r.output
    r = runner.invoke(app, ["fit", str(tmp_path), "--out", str(tmp_path / "f.png"), "--quiet"])
    assert r.exit_code == 2 and ".ply" in r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": [
        {"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()}]}))
    r = runner.invoke(app, ["fit", str(empty), "--out", str(tmp_path / "f.ply"), "--quiet"])
    assert r.exit_code == 2 and "missing" in r.stderr and not (tmp_path / "f.ply").exists()


# --- real data ------------------------------------------------------------------------------------------


@pytest.mark.data
def test_fit_on_the_lego_renders_lowers_the_loss():
    from dataclasses import replace

    from lego.fit import downscaled_record

    full = downscaled_record(load_scene(shared_data("lego")), 16)  # 50x50 px
    views = list(range(0, len(full), 10))
    record = replace(full, cameras=full.cameras.subset(views), image_paths=[full.image_paths[v] for v in views])
    config = FitConfig(iterations=30, init_points=2000, device="cpu", backend="torch", holdout=0, eval_train=True)
    start, _ = initial_gaussians(record, config, torch.Generator().manual_seed(0))
    loss0, _ = evaluate_views(start, record, backend="torch")
    fitted, report = fit_gaussians(record, config, quiet=True)
    assert report.init == "random" and report.image_size == (50, 50) and report.views == 10
    assert report.train_loss < 0.85 * loss0, (loss0, report.train_loss)  # measured 0.45 -> 0.32
