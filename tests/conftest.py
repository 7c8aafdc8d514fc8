import json
import math
import os
import sys

import imageio.v2 as imageio
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# The real lego scene (400x400) lies beside the project in ../shared/data; NERF_LEGO_DIR
# points elsewhere. Tests that need it are skipped, saying so, where it is absent.
LEGO = os.environ.get("NERF_LEGO_DIR", os.path.join(ROOT, "..", "shared", "data", "nerf_synthetic", "lego"))
needs_lego = pytest.mark.skipif(not os.path.isfile(os.path.join(LEGO, "transforms_train.json")),
                                reason=f"lego scene not found at {LEGO} (set NERF_LEGO_DIR)")


def builtin():
    """data/builtin/prepare.py, as nerf_single.py loads it."""
    import nerf_single as ns
    return ns.data_script("builtin/prepare.py")


def write_scene(root, n=4, H=8, W=8, camera_angle_x=0.8, seed=0, splits=("train", "val", "test")):
    """A tiny Blender-format scene of random RGBA images on cameras of radius 4 around the
    origin. Returns {split: [uint8 RGBA arrays]} for checking what the loader made of them."""
    import nerf_single as ns
    rng = np.random.default_rng(seed)
    out = {}
    for split in splits:
        os.makedirs(os.path.join(root, split), exist_ok=True)
        frames, imgs = [], []
        for k in range(n):
            img = rng.integers(0, 256, size=(H, W, 4), dtype=np.uint8)
            imageio.imwrite(os.path.join(root, split, f"r_{k}.png"), img)
            c2w = ns.pose_spherical(360.0 * k / n, -30.0, 4.0).tolist()
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w})
            imgs.append(img)
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as f:
            json.dump({"camera_angle_x": camera_angle_x, "frames": frames}, f)
        out[split] = imgs
    return out


def tiny_config(scene_dir, out_dir, **kw):
    """A network and sampler small enough to train in seconds on a CPU: the paper's uniform
    sampler, which these tests pin down (tests/test_occupancy.py has its own)."""
    import nerf_single as ns
    base = dict(scene_dir=str(scene_dir), out_dir=str(out_dir), run_name="run", res=8, W=16, D=2, skip=0,
                L_pos=4, L_dir=2, N_coarse=8, N_fine=8, batch_rays=64, n_iters=10, warmup_iters=2,
                precrop_iters=0, testskip=2, i_print=5, i_test=1000, i_video=1000, i_save=5, precision="fp32",
                device="cpu", chunk=256, sampler="uniform")
    base.update(kw)
    return ns.Config(**base)


def step_config(scene_dir, out_dir, sampler, **kw):
    """The tiny run of the distributed tests: both samplers, fp32, a batch that halves."""
    return tiny_config(scene_dir, out_dir, sampler=sampler, batch_rays=256, occ_res=16, occ_warmup=2, occ_every=2,
                       res=16, **kw)


def fixed_grid(cfg):
    """An occupancy mask of the cells within radius 1 of the origin: the same in every process."""
    import nerf_single as ns
    grid = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu")
    centres = (torch_cells(cfg.occ_res) + 0.5) * (2 * cfg.bound / cfg.occ_res) - cfg.bound
    return grid.lookup(centres) & (centres.norm(dim=-1) < 1.0)


def torch_cells(n):
    import torch
    i = torch.arange(n ** 3)
    return torch.stack([i // n ** 2, i // n % n, i % n], -1).float()


def deterministic_samples():
    """Make training's stratified and inverse-CDF samples the evenly spaced ones, so that a
    step's result depends on its rays alone (not on which process drew which random numbers)."""
    import nerf_single as ns
    stratified, sample_pdf = ns.stratified, ns.sample_pdf
    ns.stratified = lambda near, far, R, N, perturb, device: stratified(near, far, R, N, False, device)
    ns.sample_pdf = lambda bins, weights, N, det=False, u=None: sample_pdf(bins, weights, N, det=True)
