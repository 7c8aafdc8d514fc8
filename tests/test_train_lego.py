"""End to end on the real lego scene, downsampled to 25x25: a tiny network must learn
the held-out test views far beyond what an untrained one gives, and bf16 training must
reach the test PSNR of fp32 training."""

import pytest
import torch

import nerf_single as ns
from conftest import LEGO, load_blender, needs_lego, scene_config


def lego_config(out_dir, precision):
    settings = "res=25 W=64 D=4 skip=2 N_coarse=16 N_fine=16 batch_rays=512 n_iters=400 warmup_iters=50 precrop_iters=0"
    settings = {k: int(v) for k, v in (kv.split("=") for kv in settings.split())}
    run = dict(testskip=20, i_print=100, i_test=10_000, i_video=10_000, i_save=10_000)
    return scene_config(scene_dir=LEGO, out_dir=str(out_dir), device="cpu", precision=precision, sampler="uniform",
                        **settings, **run)  # fmt: skip


@pytest.fixture(scope="module")
def lego_runs(tmp_path_factory):
    """The same run (seed, rays, network) trained in bf16 and in fp32, both evaluated in bf16
    and the fp32 one also in fp32."""
    test_views = load_blender(LEGO, "test", 25, skip=20)
    runs = {"test_views": test_views}
    for precision in ("bf16", "fp32"):
        cfg = lego_config(tmp_path_factory.mktemp(precision), precision)
        model = ns.restore(f"{ns.train(cfg)}/latest.pt").model
        runs[precision] = {"cfg": cfg, "model": model, "bf16": ns.evaluate(model, test_views, cfg, torch.bfloat16)}
    runs["fp32"]["fp32"] = ns.evaluate(runs["fp32"]["model"], test_views, runs["fp32"]["cfg"], None)
    return runs


@needs_lego
def test_tiny_network_learns_lego_test_views(lego_runs):
    cfg, test_views = lego_runs["bf16"]["cfg"], lego_runs["test_views"]
    torch.manual_seed(cfg.seed)
    untrained = ns.evaluate(ns.make_model(cfg), test_views, cfg, torch.bfloat16)["psnr"]
    background = ns.psnr(torch.ones_like(test_views.images), test_views.images)
    trained = lego_runs["bf16"]["bf16"]
    assert trained["psnr"] > untrained + 8, (trained["psnr"], untrained)
    assert trained["psnr"] > background + 6, (trained["psnr"], background)
    assert trained["ssim"] > 0.6


@needs_lego
def test_bf16_training_reaches_the_fp32_test_psnr(lego_runs):
    """Within 0.5 dB, each evaluated in its own precision; and one set of weights rendered
    in bf16 and in fp32 differs by less than 0.2 dB of test PSNR."""
    bf16, fp32 = lego_runs["bf16"]["bf16"]["psnr"], lego_runs["fp32"]["fp32"]["psnr"]
    assert abs(bf16 - fp32) < 0.5, (bf16, fp32)
    assert abs(lego_runs["fp32"]["bf16"]["psnr"] - fp32) < 0.2
