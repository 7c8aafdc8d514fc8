"""The core pieces on tiny inputs: encoding, rays, loader, schedule, metrics, files, CLI."""
import json
import math
import os
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import ROOT, tiny_config, write_scene


# ---------------------------------------------------------------- positional encoding
def test_positional_encoding_values():
    x = torch.tensor([[0.3, -1.2, 2.0], [1e-3, 0.0, -3.9]])
    L = 4
    enc = ns.positional_encoding(x, L)
    assert enc.shape == (2, 3 + 6 * L)
    assert torch.equal(enc[:, :3], x)
    for k in range(L):
        block = enc[:, 3 + 6 * k: 3 + 6 * (k + 1)]
        torch.testing.assert_close(block[:, :3], torch.sin(2.0 ** k * x))
        torch.testing.assert_close(block[:, 3:], torch.cos(2.0 ** k * x))


def test_positional_encoding_zero_frequencies_is_identity():
    x = torch.randn(5, 3)
    assert torch.equal(ns.positional_encoding(x, 0), x)


# ---------------------------------------------------------------- rays
def test_centre_ray_is_camera_minus_z():
    c2w = torch.eye(4)
    rays_o, rays_d = ns.get_rays(5, 7, 3.0, c2w)            # odd sizes: a pixel sits on the axis
    torch.testing.assert_close(rays_d[2, 3], torch.tensor([0.0, 0.0, -1.0]))
    assert torch.equal(rays_o, torch.zeros(5, 7, 3))
    # top-left pixel centre: x to the left, y up (row 0 is the top of the image)
    torch.testing.assert_close(rays_d[0, 0], torch.tensor([(0.5 - 3.5) / 3.0, -(0.5 - 2.5) / 3.0, -1.0]))


def test_rays_rotate_and_translate_with_c2w():
    a = 0.7
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    c2w = torch.eye(4)
    c2w[:3, :3] = R
    c2w[:3, 3] = torch.tensor([1.0, -2.0, 3.0])
    rays_o, rays_d = ns.get_rays(4, 6, 2.5, c2w)
    _, cam_d = ns.get_rays(4, 6, 2.5, torch.eye(4))
    torch.testing.assert_close(rays_d, cam_d @ R.T)
    torch.testing.assert_close(rays_o, c2w[:3, 3].expand(4, 6, 3))
    # the centre ray of a camera looks along -z of its rotation: -R[:, 2]
    _, d = ns.get_rays(3, 3, 2.5, c2w)
    torch.testing.assert_close(d[1, 1], -R[:, 2])


def test_pixel_rays_of_batched_cameras_project_to_their_pixel_centres():
    """Each ray of a batch, with its own camera, goes through its pixel's centre: the point
    o + d, taken back into that camera's frame, lies at depth 1 and projects to
    (i + 0.5, j + 0.5) through fx, fy, cx, cy."""
    c2w = torch.stack([ns.pose_spherical(t, p, r) for t, p, r in ((0.0, -30.0, 4.0), (90.0, -60.0, 2.5), (200.0, 10.0, 3.0))])
    i, j = torch.tensor([1.0, 4.0, 0.0]), torch.tensor([2.0, 0.0, 7.0])
    (fx, fy), (cx, cy) = (3.0, 4.5), (3.2, 2.5)
    o, d = ns.pixel_rays(i, j, (fx, fy), (cx, cy), c2w)
    for k in range(3):
        R, t = c2w[k, :3, :3].double(), c2w[k, :3, 3].double()
        assert torch.equal(o[k], c2w[k, :3, 3])
        x, y, z = (R.T @ (o[k].double() + d[k].double() - t)).tolist()
        assert z == pytest.approx(-1.0, abs=1e-6)
        assert (cx + fx * x, cy - fy * y) == pytest.approx((i[k].item() + 0.5, j[k].item() + 0.5), abs=1e-5)


# ---------------------------------------------------------------- data
def test_loader_composites_on_white_and_keeps_size(tmp_path):
    imgs = write_scene(tmp_path, n=2, H=8, W=8, camera_angle_x=0.9)
    v = ns.load_blender(str(tmp_path), "train", 8, white_bkgd=True)
    rgba = np.stack(imgs["train"]).astype(np.float32) / 255
    want = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    np.testing.assert_allclose(v.images.numpy(), want, atol=1e-6)
    np.testing.assert_allclose(v.alphas.numpy(), rgba[..., 3], atol=1e-6)
    assert v.camera.focal == pytest.approx((0.5 * 8 / math.tan(0.45),) * 2)
    assert v.camera.center == (4.0, 4.0)
    black = ns.load_blender(str(tmp_path), "train", 8, white_bkgd=False)
    np.testing.assert_allclose(black.images.numpy(), rgba[..., :3] * rgba[..., 3:], atol=1e-6)


def test_loader_area_downsamples_and_scales_focal(tmp_path):
    imgs = write_scene(tmp_path, n=2, H=8, W=8, camera_angle_x=0.9)
    v = ns.load_blender(str(tmp_path), "train", 4)
    rgba = np.stack(imgs["train"]).astype(np.float32) / 255
    comp = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    want = comp.reshape(2, 4, 2, 4, 2, 3).mean((2, 4))         # 2x2 box average
    np.testing.assert_allclose(v.images.numpy(), want, atol=1e-5)
    full = ns.load_blender(str(tmp_path), "train", 8)
    assert v.camera.focal[0] == pytest.approx(full.camera.focal[0] / 2)
    assert (v.camera.height, v.camera.width) == (4, 4)
    with pytest.raises(ns.UserError, match="larger"):
        ns.load_blender(str(tmp_path), "train", 16)


def test_loader_testskip(tmp_path):
    write_scene(tmp_path, n=6)
    v = ns.load_blender(str(tmp_path), "test", 8, skip=4)
    full = ns.load_blender(str(tmp_path), "test", 8)
    assert len(v.poses) == 2
    assert torch.equal(v.poses[1], full.poses[4])


def test_loader_missing_scene_says_how_to_get_it(tmp_path):
    with pytest.raises(ns.UserError, match="data/README.md"):
        ns.load_blender(str(tmp_path / "nope"), "train", 8)


# ---------------------------------------------------------------- schedule, EMA, metrics
def test_lr_schedule_warmup_then_exponential_decay():
    cfg = ns.Config(lr=5e-4, warmup_iters=1000, lr_decay=250)
    assert ns.get_lr(0, cfg) == pytest.approx(5e-4 / 1000 * 0.1 ** (0 / 250_000))
    assert ns.get_lr(499, cfg) == pytest.approx(5e-4 * 0.5 * 0.1 ** (499 / 250_000))
    assert ns.get_lr(250_000, cfg) == pytest.approx(5e-5)
    assert ns.get_lr(500_000, cfg) == pytest.approx(5e-6)
    lrs = [ns.get_lr(i, cfg) for i in range(0, 3000, 10)]
    peak = int(np.argmax(lrs))
    assert 98 <= peak <= 100                                   # rises to step ~1000, then falls
    assert all(a < b for a, b in zip(lrs[:peak], lrs[1:peak + 1]))
    assert all(a > b for a, b in zip(lrs[peak:], lrs[peak + 1:]))


def test_ema_moves_towards_weights_with_warmup_decay():
    torch.manual_seed(0)
    model = torch.nn.Linear(2, 2)
    ema = ns.EMA(model, 0.9999)
    start = ema.shadow.weight.clone()
    assert not ema.shadow.weight.requires_grad
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema.update(model)                          # 1st update: decay (1 + 1) / (10 + 1)
    d = 2 / 11
    torch.testing.assert_close(ema.shadow.weight, d * start + (1 - d) * 1.0)


def test_psnr_and_ssim_values():
    a = torch.full((16, 16, 3), 0.25)
    b = torch.full((16, 16, 3), 0.75)
    assert ns.psnr(a, b) == pytest.approx(-10 * math.log10(0.25))
    x = torch.rand(20, 20, 3, generator=torch.Generator().manual_seed(0))
    assert ns.ssim(x, x) == pytest.approx(1.0, abs=1e-5)
    # constant images: variances vanish and SSIM is the luminance term alone
    c1 = 0.01 ** 2
    assert ns.ssim(a, b) == pytest.approx((2 * 0.25 * 0.75 + c1) / (0.25 ** 2 + 0.75 ** 2 + c1), rel=1e-5)
    y = (x + 0.1 * torch.randn(20, 20, 3, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    assert ns.ssim(x, y) == pytest.approx(ns.ssim(y, x), rel=1e-5)
    assert 0.3 < ns.ssim(x, y) < 0.99


# ---------------------------------------------------------------- checkpoints and resume
def test_checkpoint_round_trip_and_exact_resume(tmp_path):
    write_scene(tmp_path / "scene")
    straight = tiny_config(tmp_path / "scene", tmp_path / "a", n_iters=10)
    ns.train(straight)
    first = tiny_config(tmp_path / "scene", tmp_path / "b", n_iters=5)
    ns.train(first)
    ckpt = torch.load(tmp_path / "b" / "run" / "latest.pt", weights_only=True)
    assert ckpt["iter"] == 5 and ckpt["config"]["n_iters"] == 5
    assert set(ckpt) >= {"model", "ema", "optimizer", "scaler", "rng", "config", "train_time"}
    # latest.pt is a copy of the newest numbered checkpoint
    run = tmp_path / "b" / "run"
    assert (run / "ckpt_000005.pt").read_bytes() == (run / "latest.pt").read_bytes()
    assert not any(p.endswith(".tmp") for p in os.listdir(run))
    second = tiny_config(tmp_path / "scene", tmp_path / "b", n_iters=10)
    ns.train(second, resume=str(tmp_path / "b" / "run" / "latest.pt"))
    a = torch.load(tmp_path / "a" / "run" / "latest.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "run" / "latest.pt", weights_only=True)
    assert b["iter"] == 10
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
        assert torch.equal(a["ema"]["shadow"][k], b["ema"]["shadow"][k]), k
    # and training changed the weights at all
    assert not torch.equal(a["model"]["fine.rgb_layer.weight"], ckpt["model"]["fine.rgb_layer.weight"])
    lines = [json.loads(l) for l in open(tmp_path / "b" / "run" / "metrics.jsonl")]
    assert [r["iter"] for r in lines if "loss" in r] == [5, 10]


def test_eval_matches_its_pngs_and_render_writes_frames(tmp_path):
    write_scene(tmp_path / "scene", n=4)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20)
    ns.train(cfg)
    ckpt = str(tmp_path / "out" / "run" / "latest.pt")
    r = ns.run_eval(ckpt, {})
    out_dir = tmp_path / "out" / "run" / "eval_000020"
    saved = json.load(open(out_dir / "results.json"))
    assert saved["psnr"] == pytest.approx(r["psnr"])
    gt = ns.load_blender(str(tmp_path / "scene"), "test", 8, skip=2).images
    recomputed = []
    for k, view in enumerate(saved["views"]):
        side = imageio.imread(out_dir / f"r_{view['view']:03d}.png").astype(np.float32) / 255
        assert side.shape == (8, 24, 3)
        recomputed.append(ns.psnr(torch.from_numpy(side[:, :8]), gt[k]))
        np.testing.assert_allclose(side[:, 8:16], gt[k].numpy(), atol=0.5 / 255 + 1e-6)
    assert np.mean(recomputed) == pytest.approx(saved["psnr"], abs=0.1)
    video = ns.run_render(ckpt, {}, n_frames=5, fps=10)
    frames = imageio.mimread(video)
    assert len(frames) == 5 and frames[0].shape == (8, 8, 3)
    assert np.std(np.stack(frames).astype(np.float32)) > 0


# ---------------------------------------------------------------- command line
def test_parse_args_types_every_config_field_kind():
    cmd, opts, over = ns.parse_args(["render", "--checkpoint", "x.pt", "--n_frames", "7", "--res", "50",
                                     "--lr", "1e-3", "--white_bkgd", "false", "--run_name", "r"])
    assert (cmd, opts) == ("render", {"checkpoint": "x.pt", "n_frames": 7, "fps": 30})
    assert over == {"res": 50, "lr": 1e-3, "white_bkgd": False, "run_name": "r"}
    assert ns.parse_args([]) == ("train", {}, {})


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, os.path.join(ROOT, "nerf_single.py"), *args],
                          capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("args, word", [
    (["train", "--bogus", "1"], "--bogus"),
    (["train", "--res", "abc"], "--res"),
    (["train", "--white_bkgd", "maybe"], "--white_bkgd"),
    (["train", "--lr"], "--lr"),
    (["fly"], "fly"),
    (["eval"], "--checkpoint"),
    (["train", "--near", "6", "--far", "2"], "near"),
    (["train", "--N_coarse", "0"], "N_coarse"),
    (["train", "--D", "4", "--skip", "3"], "skip"),
    (["eval", "--checkpoint", "missing.pt"], "missing.pt"),
])
def test_cli_errors_are_one_line_with_exit_code_2(tmp_path, args, word):
    p = run_cli(*args, cwd=tmp_path)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and word in lines[0], p.stderr


def test_default_run_without_data_says_how_to_get_it(tmp_path):
    p = run_cli(cwd=tmp_path)
    assert p.returncode == 2
    assert "data/nerf_synthetic/lego" in p.stderr and "data/README.md" in p.stderr
    assert not os.path.exists(tmp_path / "checkpoints")


@pytest.mark.parametrize("field, value", [("occ_res", "100000"), ("W", "1000000"), ("D", "500"), ("res", "100000"),
                                          ("N_coarse", "5000"), ("N_fine", "100000"), ("chunk", "10000000"),
                                          ("batch_rays", "10000000"), ("lr", "nan"), ("time_budget", "-1")])
def test_a_setting_that_would_exhaust_memory_is_refused_before_anything_is_read(tmp_path, monkeypatch, capsys, field, value):
    monkeypatch.chdir(tmp_path)                # no scene here: reading it would be the error instead
    assert ns.main(["train", f"--{field}", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {field} must be"), err
    assert not os.path.exists(tmp_path / "checkpoints")


@pytest.mark.parametrize("field, value, words", [("W", "16", "W must be int, got '16'"), ("occ_res", 100000, "occ_res must be in"),
                                                 ("white_bkgd", 1, "white_bkgd must be bool"), ("lr", None, "lr must be float")])
def test_a_checkpoint_config_of_the_wrong_type_or_size_is_refused(tmp_path, capsys, field, value, words):
    write_scene(tmp_path / "scene")
    run = ns.train(tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=2, i_save=2))
    state = torch.load(os.path.join(run, "latest.pt"), weights_only=True)
    state["config"][field] = value
    torch.save(state, tmp_path / "edited.pt")
    for argv in (["eval", "--checkpoint", str(tmp_path / "edited.pt")], ["train", "--resume", str(tmp_path / "edited.pt")]):
        assert ns.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err


def test_help_lists_every_config_field_with_its_comment(capsys):
    with pytest.raises(SystemExit):
        ns.main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    source = open(os.path.join(ROOT, "nerf_single.py")).read()
    for f in ns.fields(ns.Config):
        line = next(l for l in source.splitlines() if l.strip().startswith(f"{f.name}: "))
        comment = line.split("#", 1)[1].strip()
        assert f"--{f.name}" in help_text and f"{comment} [{f.default!r}]" in help_text, f.name


def test_a_preset_sets_its_fields_under_the_ones_given(monkeypatch):
    seen = []
    monkeypatch.setattr(ns, "train", lambda cfg, resume=None: seen.append(cfg))
    assert ns.main(["--preset", "demo", "--n_iters", "7"]) == 0
    want = ns.Config(**{**ns.PRESETS["demo"], "n_iters": 7})
    assert seen == [want] and want.scene_dir == "builtin" and want.n_iters == 7
    assert ns.main(["train", "--preset", "cpu"]) == 0 and seen[-1] == ns.Config(**ns.PRESETS["cpu"])
    assert ns.main([]) == 0 and seen[-1] == ns.Config()           # no preset: the paper's settings
    assert ns.main(["--preset", "nope"]) == 2


def test_a_preset_with_resume_is_refused(tmp_path, capsys):
    assert ns.main(["train", "--resume", "x.pt", "--preset", "demo"]) == 2
    assert "--preset is for a new run" in capsys.readouterr().err
