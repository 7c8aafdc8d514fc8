"""End to end on the real lego scene, downsampled to 25x25: a tiny network must learn the held-out test views
far beyond what an untrained one gives, and bf16 training must reach the test PSNR of fp32 training."""

import pytest
import torch

import nerf_single as ns
from conftest import LEGO, load_blender, needs_lego, scene_config

# a tiny network that learns: 18.8 to 18.9 dB of test PSNR over seeds 0, 1, 2 (an untrained one: 10.0 dB)
LEARNS = "W=64 D=4 skip=2 N_coarse=16 N_fine=16 batch_rays=128 n_iters=250 warmup_iters=30 lr=2e-3"
# bf16 against fp32: a network small enough that bf16 trains it in seconds where bf16 is emulated (7x fp32's time)
PRECISIONS = "W=32 D=2 skip=0 N_coarse=8 N_fine=8 batch_rays=128 n_iters=100 warmup_iters=10 lr=5e-3"


def lego_config(out_dir, precision, settings):
    settings = {k: float(v) if "." in v or "e" in v else int(v) for k, v in (kv.split("=") for kv in settings.split())}
    run = dict(testskip=20, i_print=100, i_test=10_000, i_video=0, i_save=10_000)
    return scene_config(scene_dir=LEGO, out_dir=str(out_dir), device="cpu", precision=precision, sampler="uniform",
                        res=25, precrop_iters=0, **settings, **run)  # fmt: skip


def trained(tmp_path_factory, precision, settings):
    cfg = lego_config(tmp_path_factory.mktemp(precision), precision, settings)
    return cfg, ns.restore(f"{ns.train(cfg)}/latest.pt").model


@pytest.fixture(scope="module")
def test_views():
    return load_blender(LEGO, "test", 25, skip=20)


@needs_lego
def test_tiny_network_learns_lego_test_views(tmp_path_factory, test_views):
    cfg, model = trained(tmp_path_factory, "fp32", LEARNS)
    torch.manual_seed(cfg.seed)
    untrained = ns.evaluate(ns.make_model(cfg), test_views, cfg, None)["psnr"]
    background = ns.psnr(torch.ones_like(test_views.images), test_views.images)
    result = ns.evaluate(model, test_views, cfg, None)
    assert result["psnr"] > untrained + 8, (result["psnr"], untrained)
    assert result["psnr"] > background + 6, (result["psnr"], background)
    assert result["ssim"] > 0.6


@needs_lego
def test_bf16_training_reaches_the_fp32_test_psnr(tmp_path_factory, test_views):
    """The same run (seed, rays, network) in bf16 and in fp32: within 0.5 dB, each evaluated in its own precision;
    and the fp32 weights rendered in bf16 and in fp32 differ by less than 0.2 dB of test PSNR."""
    (cfg, bf16), (_, fp32) = (trained(tmp_path_factory, p, PRECISIONS) for p in ("bf16", "fp32"))
    scores = {
        "bf16": ns.evaluate(bf16, test_views, cfg, torch.bfloat16)["psnr"],
        "fp32": ns.evaluate(fp32, test_views, cfg, None)["psnr"],
        "fp32 in bf16": ns.evaluate(fp32, test_views, cfg, torch.bfloat16)["psnr"],
    }
    torch.manual_seed(cfg.seed)
    untrained = ns.evaluate(ns.make_model(cfg), test_views, cfg, None)["psnr"]
    assert scores["fp32"] > untrained + 4, (scores, untrained)  # both learnt: the comparison means something
    assert abs(scores["bf16"] - scores["fp32"]) < 0.5, scores
    assert abs(scores["fp32 in bf16"] - scores["fp32"]) < 0.2, scores
