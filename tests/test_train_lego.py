"""End to end on the real lego scene, downsampled to 25x25: a tiny network must learn
the held-out test views far beyond what an untrained one gives."""
import torch

import nerf_single as ns
from conftest import LEGO, needs_lego


@needs_lego
def test_tiny_network_learns_lego_test_views(tmp_path):
    cfg = ns.Config(scene_dir=LEGO, out_dir=str(tmp_path), res=25, W=64, D=4, skip=2, N_coarse=16,
                    N_fine=16, batch_rays=1024, n_iters=400, warmup_iters=50, precrop_iters=0,
                    testskip=20, i_print=100, i_test=10_000, i_video=10_000, i_save=10_000,
                    device="cpu", precision="bf16")
    test_views = ns.load_blender(LEGO, "test", 25, skip=20)
    device = torch.device("cpu")
    torch.manual_seed(cfg.seed)
    untrained = ns.evaluate(ns.make_model(cfg), test_views, cfg, device, torch.bfloat16)["psnr"]
    background = ns.psnr(torch.ones_like(test_views.images), test_views.images)
    run = ns.train(cfg)
    _, model, _ = ns.model_from_checkpoint(f"{run}/latest.pt")
    trained = ns.evaluate(model, test_views, cfg, device, torch.bfloat16)
    assert trained["psnr"] > untrained + 8, (trained["psnr"], untrained)
    assert trained["psnr"] > background + 6, (trained["psnr"], background)
    assert trained["ssim"] > 0.6
