"""mini-NeRF: NeRF (Mildenhall et al., 2020, "Representing Scenes as Neural Radiance Fields
for View Synthesis") in one file of PyTorch.

Reading order: Config, then the paper's path, which `--sampler uniform` trains: rays (get_rays,
ndc_rays), positional_encoding, the NeRF MLP, volume_render (Eq. 3), sample_pdf (section 5.2) and
render_rays. Then what models only what a scene needs: the occupancy grid, whose sampler (the default)
queries the networks only where the scene is, and contracted space for captures that see all around.
Then the data, and the loop: train_step (Eq. 6), EMA, evaluate, train, eval, render, view. What keeps a
run alive (processes under torchrun, failures, signals, files written whole) is in runtime.py; the browser
viewer (viser) is in viewer.py.

    python nerf_single.py --preset demo         # the built-in scene on a CPU: train, then test
    python data/nerf_synthetic/prepare.py lego  # download lego into data/nerf_synthetic/lego
    python nerf_single.py [--preset cpu]        # lego at 400x400 (a GPU), or 100x100 in 10 minutes on a CPU
    python nerf_single.py train --resume checkpoints/lego/latest.pt --n_iters 300000   # any Config field: --name value
    python nerf_single.py eval --checkpoint checkpoints/lego/latest.pt                 # score the test views
    python nerf_single.py render --checkpoint checkpoints/lego/latest.pt               # a video (--path orbit, arc)
    python nerf_single.py view --checkpoint checkpoints/lego/latest.pt   # look around it in the browser (train --view)
"""

import argparse
import collections
import contextlib
import copy
import functools
import inspect
import json
import math
import os
import re
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass, fields, replace

import imageio.v2 as imageio
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

import runtime
from data import DataError, scenes
from data.lens import undistort
from data.scenes import view_camera


# ----------------------------------------------------------------------------- Config
@dataclass
class Config:
    # data: a scene's folder, Blender or LLFF (data/README.md); a 0 or auto below is the scene's, decided at the start
    scene_dir: str = "data/nerf_synthetic/lego"  # the scene's folder, or builtin | builtin-forward: a built-in scene
    res: int = 0  # image width in pixels, area-downsampled from the images read (0: 400 for Blender, else theirs)
    factor: int = 0  # LLFF: read images_<factor>/ (0: the smallest there are); res then downsamples further
    white_bkgd: bool = True  # composite on white: Blender scenes are rendered on transparency (photographs never are)
    random_bkgd: bool = True  # training rays put on a random colour where images have alpha (Instant-NGP): no white fog
    holdout: str = "val"  # the views scored during training: val (choose settings on them) | test
    testskip: int = 0  # score every testskip-th held-out view (0: every 8th of Blender's, all of LLFF's 1 in 8)
    scene_space: str = "auto"  # ndc: forward-facing (the paper's) | box: around the object | contract: all of space
    near: float = 0.0  # t_n: where samples start along a ray (0: the scene's: 2 for Blender, from the bounds)
    far: float = 0.0  # t_f: where they end (0: the scene's: 6 for Blender, from the bounds)
    # model (paper, Appendix A)
    L_pos: int = 10  # frequencies of gamma(x): 3 + 6*10 = 63 inputs
    L_dir: int = 4  # frequencies of gamma(d): 3 + 6*4 = 27 inputs
    D: int = 8  # layers of the position trunk
    W: int = 256  # their width; the view branch is W/2 wide
    W_coarse: int = 0  # the coarse network's width (0: W, the paper's); it only guides the fine samples
    skip: int = 4  # gamma(x) is concatenated again after this layer (0-based)
    N_coarse: int = 64  # stratified samples per ray, for the coarse network
    N_fine: int = 128  # extra samples per ray from sample_pdf; the fine network sees both sets
    # samplers
    sampler: str = "occupancy"  # occupancy: query the MLP only where a grid says the scene is | uniform: the paper's
    bound: float = 0.0  # the scene lies in [-bound, bound]^3 (0: 1.5 for Blender, else the scene's; contract: 2 radii)
    occ_res: int = 128  # occupancy: grid cells per side
    occ_thresh: float = 0.05  # occupancy: a cell is empty when alpha across it stays below this (or the mean)
    occ_warmup: int = 256  # occupancy: iterations before the grid's first measurement
    occ_block: int = 1  # occupancy: the warm-up's sweeps but the last measure one point per block of occ_block^3 cells
    occ_every: int = 16  # occupancy: iterations between grid updates
    occ_decay: float = 0.95  # occupancy: running-max decay of a cell's density per update
    occ_sight: float = 0.02  # occupancy: empty too unless a training ray entered it lately with T_i >= this
    occ_samples: float = 0.0  # occupancy: a ray's coarse samples per occupied cell it crosses (0: N_coarse on all)
    T_min: float = 1e-4  # occupancy, rendering: stop a ray once T_i falls below this
    # optimisation
    batch_rays: int = 4096  # random rays per training step
    lr: float = 5e-4  # Adam's learning rate after the warm-up
    warmup_iters: int = 1000  # iterations of linear LR warm-up
    lr_decay: int = 250  # the LR falls 10x every lr_decay thousand iterations
    n_iters: int = 200_000  # training iterations
    time_budget: float = 0.0  # also stop after this many seconds of training (0: no limit)
    ema_decay: float = 0.9999  # EMA of the weights: the EMA weights are the ones evaluated and rendered
    precrop_iters: int = 500  # the first iterations sample only the image centre ...
    precrop_frac: float = 0.5  # ... this fraction of it, so white scenes do not collapse to empty space
    collapse_check: int = 2000  # warn if the train PSNR is still at the background-only level here
    stall_check: int = 300  # warn if the train PSNR has not risen STALL_DB above the first iterations' by here
    # device and precision
    device: str = "auto"  # auto (cuda, then mps, then cpu) | cuda | mps | cpu
    precision: str = "auto"  # the MLP's autocast: auto (fp16 on cuda, bf16 on mps or a native-bf16 CPU) | fp32 | bf16
    seed: int = 0  # seed of the initialisation and of the ray sampling
    chunk: int = 8192  # rays per forward pass when rendering whole images
    # run: files go to out_dir/run_name
    out_dir: str = "checkpoints"  # the folder of all runs
    run_name: str = ""  # this run's folder; empty: the scene folder's name (lego, builtin)
    i_print: int = 100  # iterations between log lines and metrics.jsonl records
    i_test: int = 10_000  # iterations between held-out test evaluations (and at the end)
    i_video: int = 100_000  # iterations between videos of VIDEO_FRAMES frames, and at the end (0: none; see render)
    i_save: int = 10_000  # iterations between checkpoints (and at the end)
    end_share: float = 0.1  # under a time budget, the end's held-out scores and video take this share of it (0: all)


# --preset NAME: a named set of Config overrides, under the settings given
# fmt: off
PRESETS = {
    # the paper's training (section 5.3, Appendix A): the uniform sampler, 64 + 128 samples, 4,096 rays, Adam at 5e-4
    # decaying to 5e-5 over 200k iterations, no warm-up, the raw weights (EMA decay 0), fp32, lego at 800x800 on white;
    # as in the original code the encoding omits pi; no centre crops (its lego config's 500: --precrop_iters 500 if it
    # collapses)
    "paper": dict(sampler="uniform", N_coarse=64, N_fine=128, batch_rays=4096, lr=5e-4, lr_decay=200, warmup_iters=0,
                  n_iters=200_000, ema_decay=0.0, precision="fp32", res=800, precrop_iters=0, near=2.0, far=6.0,
                  random_bkgd=False),
    # lego at 100x100 for 10 minutes on a 2-core CPU: the benchmark's best, chosen on val (docs/results.md); the grid
    # measured from iteration 128, not 256, its first sweeps by blocks of 2^3 cells: sooner pruned and 8x cheaper to
    # measure, the first minute trains and scores faster (sections 28, 29); a ray's samples by the occupied cells it
    # crosses, up to 12 + 24: a fifth fewer queries, none of what a ray needs (section 31)
    "cpu": dict(res=100, W=128, W_coarse=64, N_coarse=12, N_fine=24, batch_rays=512, lr=4e-3, lr_decay=12,
                warmup_iters=30, precrop_iters=100, occ_warmup=128, occ_block=2, occ_samples=1.0, time_budget=600.0,
                n_iters=10**7, i_print=250, i_test=10**7, i_save=2000, i_video=10**7, device="cpu", precision="auto"),
    # the built-in scene at 64x64 on a CPU in a few minutes: the whole loop, from nothing to a test score
    "demo": dict(scene_dir="builtin", holdout="test", res=64, W=64, D=4, skip=1, N_coarse=16, N_fine=32,
                 batch_rays=1024, lr=2e-3, warmup_iters=50, precrop_iters=0, occ_warmup=100, occ_res=64, n_iters=1500,
                 i_print=250, i_test=10**7, i_save=500, i_video=10**7, device="cpu", precision="auto"),
}
# a capture (--scene_dir) 240 px wide for 10 CPU minutes: cpu's network, the uniform sampler, no crops (chosen on val)
PRESETS["capture-cpu"] = dict(PRESETS["cpu"], res=240, precrop_iters=0, sampler="uniform")

# closed ranges; the upper ends stop a value that would exhaust memory before anything is allocated
LIMITS = {
    "res": (0, 16384), "factor": (0, 64), "testskip": (0, None), "L_pos": (0, 30), "L_dir": (0, 30), "D": (2, 64),
    "W": (2, 4096), "W_coarse": (0, 4096), "N_coarse": (3, 1024), "N_fine": (1, 2048), "occ_res": (1, 512),
    "occ_thresh": (0, 1), "occ_warmup": (0, None), "occ_block": (1, None), "occ_every": (1, None),
    "occ_decay": (0, 1), "occ_sight": (0, 1), "occ_samples": (0, 1024),
    "batch_rays": (1, 1 << 16), "warmup_iters": (0, None), "lr_decay": (1, None), "n_iters": (1, None),
    "time_budget": (0, math.inf), "precrop_iters": (0, None), "collapse_check": (0, None),
    "stall_check": (0, None), "chunk": (1, 1 << 16),
    "i_print": (1, None), "i_test": (1, None), "i_video": (0, None), "i_save": (1, None),
    "end_share": (0, math.inf),
}
CHOICES = {
    "holdout": ("val", "test"), "sampler": ("occupancy", "uniform"), "device": ("auto", "cuda", "mps", "cpu"),
    "precision": ("auto", "fp32", "bf16", "fp16"), "scene_space": ("auto", "ndc", "box", "contract"),
}
# fmt: on


def preset_config(name, overrides):
    """The Config of preset `name` (none: the defaults) under the settings given. A preset's res is at most the
    images' own width: a capture narrower than it is read as it is (a --res given is the user's, and refused
    where it would upsample). A scene that cannot be read keeps it: the run says why it cannot."""
    preset = PRESETS.get(name, {})
    cfg = Config(**{**preset, **overrides})
    if "res" in preset and "res" not in overrides and cfg.scene_dir not in scenes.BUILTIN:
        try:
            cfg = replace(cfg, res=min(cfg.res, scenes.widest(cfg.scene_dir, cfg.factor)))
        except DataError:
            pass
    return cfg


def check_config(cfg):
    """Every field's type and range, and how fields relate: a bad setting is one line naming it."""
    for f in fields(Config):
        v, (lo, hi) = getattr(cfg, f.name), LIMITS.get(f.name, (None, None))
        if not (type(v) is f.type or f.type is float and type(v) is int):
            raise runtime.UserError(f"{f.name} must be {f.type.__name__}, got {v!r}")
        if lo is not None and not (lo <= v and (hi is None or v <= hi)):
            raise runtime.UserError(f"{f.name} must be in [{lo}, {'...' if hi is None else hi}], got {v}")
        if v not in CHOICES.get(f.name, (v,)):
            raise runtime.UserError(f"{f.name} must be {' or '.join(CHOICES[f.name])}, got {v!r}")
    near_far = 0 <= cfg.near and (cfg.far == 0 or cfg.near < cfg.far < math.inf)
    for ok, msg in [
        (near_far, f"need 0 <= near < far, got {cfg.near}, {cfg.far}"),
        (cfg.W_coarse != 1, "W_coarse must be 0 (the width W) or at least 2"),
        (0 <= cfg.skip < cfg.D - 1, f"skip must be a layer index below D-1={cfg.D - 1} (a layer follows it)"),
        (0 < cfg.lr < math.inf, f"lr must be positive, got {cfg.lr}"),
        (0 <= cfg.bound < math.inf, f"bound must be positive (0: the scene's), got {cfg.bound}"),
        (0 <= cfg.ema_decay < 1, f"ema_decay must be in [0, 1), got {cfg.ema_decay}"),
        (0 < cfg.precrop_frac <= 1, f"precrop_frac must be in (0, 1], got {cfg.precrop_frac}"),
        (0 <= cfg.T_min < 1, f"T_min must be in [0, 1), got {cfg.T_min}"),
        (cfg.occ_res % cfg.occ_block == 0, f"occ_block must divide occ_res, got {cfg.occ_block} and {cfg.occ_res}"),
    ]:
        if not ok:
            raise runtime.UserError(msg)


# ----------------------------------------------------------------------------- rays
def pixel_rays(i, j, focal, center, c2w, dist=None):
    """Rays r(t) = o + t d through pixel centres (column i, row j), each of its camera: focal (fx, fy),
    center (cx, cy) in pixels ([..., 2] or one pair), c2w [..., 4, 4], and where a lens bends them its
    coefficients dist [..., 5] or, a fisheye's, [..., 4] (data/lens.py). OpenGL camera axes: d is 1 deep along -z."""
    focal, center = (torch.as_tensor(v, dtype=torch.float32, device=c2w.device) for v in (focal, center))
    x, y = (i + 0.5 - center[..., 0]) / focal[..., 0], (j + 0.5 - center[..., 1]) / focal[..., 1]
    if dist is not None:
        x, y, _ = undistort(x, y, dist)  # found at every pixel: the readers refuse a lens where it is not
    dirs = torch.stack([x, -y, -torch.ones_like(x)], -1)
    rays_d = (c2w[..., :3, :3] @ dirs[..., None])[..., 0]
    return c2w[..., :3, 3].expand_as(rays_d), rays_d


def get_rays(height, width, focal, c2w, center=None, dist=None):
    """All rays of one camera, [height, width, 3] each; `focal` is f or (fx, fy)."""
    focal = (focal, focal) if isinstance(focal, (int, float)) else focal
    rows, cols = (torch.arange(n, dtype=torch.float32, device=c2w.device) for n in (height, width))
    j, i = torch.meshgrid(rows, cols, indexing="ij")
    return pixel_rays(i, j, focal, (width / 2, height / 2) if center is None else center, c2w, dist)


def unit(rays_d):  # the directions d the network sees a ray's samples along (NDC rays keep their world ones)
    return rays_d / rays_d.norm(dim=-1, keepdim=True)


def ndc_rays(rays_o, rays_d, scale, near=1.0):
    """Rays of a forward-facing scene in normalized device coordinates (paper, Appendix C). The camera's
    projection, looking down -z with focal (fx, fy) over a width x height image, maps a point (x, y, z)
    in front of it (z < 0) into the cube [-1, 1]^3, the plane z = -near to z' = -1, infinity to z' = 1:

        (x', y', z') = (-a_x x / z, -a_y y / z, 1 + 2 near / z),   scale (a_x, a_y) = (2 fx / width, 2 fy / height)
    A ray o + t d, first moved along itself to the near plane (o_z = -near), maps to the ray o' + t' d':

        o' = (-a_x o_x / o_z, -a_y o_y / o_z, 1 + 2 near / o_z)
        d' = (-a_x (d_x / d_z - o_x / o_z), -a_y (d_y / d_z - o_y / o_z), -2 near / o_z)
    so straight lines stay straight, and t' = 1 - o_z / z runs from 0 at the near plane to 1 at infinity,
    linear in disparity: samples spread evenly in t' spend most of themselves near the camera, and the
    whole depth of an unbounded forward-facing scene fits in t' in [0, 1]."""
    o = rays_o + (-(near + rays_o[..., 2]) / rays_d[..., 2])[..., None] * rays_d
    (a_x, a_y), (ox, oy, oz), (dx, dy, dz) = scale, o.unbind(-1), rays_d.unbind(-1)
    o_ndc = torch.stack([-a_x * ox / oz, -a_y * oy / oz, 1 + 2 * near / oz], -1)
    d_ndc = torch.stack([-a_x * (dx / dz - ox / oz), -a_y * (dy / dz - oy / oz), -2 * near / oz], -1)
    return o_ndc, d_ndc


# ----------------------------------------------------------------------------- positional encoding
def positional_encoding(x, L):
    """gamma(x) = (x, sin(2^0 x), cos(2^0 x), ..., sin(2^{L-1} x), cos(2^{L-1} x)), [..., 3 + 6L].
    Frequencies 2^k without the paper's pi, as in the original code: scene points reach |x| ~ 4.
    In fp32 always: at L=10, 2^9 x needs more mantissa than bf16 or fp16 has."""
    with torch.autocast(x.device.type, enabled=False):
        x = x.float()
        xf = x[..., None, :] * (2.0 ** torch.arange(L, dtype=torch.float32, device=x.device))[:, None]  # [..., L, 3]
        return torch.cat([x, torch.stack([torch.sin(xf), torch.cos(xf)], -2).flatten(-3)], -1)


# ----------------------------------------------------------------------------- the NeRF MLP
class NeRF(nn.Module):
    """F(x, d) -> (c, sigma) (paper, Fig. 7): D layers of width W on gamma(x), with gamma(x)
    concatenated again after layer `skip`; sigma from the trunk alone, so it does not depend
    on the view; the colour from the trunk's features and gamma(d) through one layer of W/2."""

    def __init__(self, L_pos, L_dir, D, W, skip):
        super().__init__()
        self.L_pos, self.L_dir, self.skip = L_pos, L_dir, skip
        pos_ch, dir_ch = 3 + 6 * L_pos, 3 + 6 * L_dir
        widths_in = [pos_ch] + [W + (pos_ch if i == skip + 1 else 0) for i in range(1, D)]
        self.pts_layers = nn.ModuleList(nn.Linear(width_in, W) for width_in in widths_in)
        self.sigma_layer, self.feature_layer = nn.Linear(W, 1), nn.Linear(W, W)  # sigma, and the trunk's features
        self.dir_layer, self.rgb_layer = nn.Linear(W + dir_ch, W // 2), nn.Linear(W // 2, 3)  # with gamma(d): colour
        # the original code's (Keras's) initialisation: PyTorch's shrinks the signal layer by layer until the biases
        # alone set sigma's sign, below 0 at every point, a ReLU dead from birth (docs/results.md §16, §24)
        for layer in self.modules():
            if isinstance(layer, nn.Linear):
                nn.init.xavier_uniform_(layer.weight)
                nn.init.zeros_(layer.bias)

    def trunk(self, x):
        g = h = positional_encoding(x, self.L_pos)
        for i, layer in enumerate(self.pts_layers):
            h = F.relu(layer(h))
            if i == self.skip:
                h = torch.cat([h, g.to(h.dtype)], -1)
        return h

    def density(self, x):  # sigma before ReLU at points x [..., 3], without the colour branch
        return self.sigma_layer(self.trunk(x))[..., 0]

    def forward(self, x, d):
        """Raw [..., 4] (rgb logits, sigma before ReLU) at x [..., 3] seen along unit d (one per ray suffices)."""
        h = self.trunk(x)
        feature = self.feature_layer(h)
        gd = positional_encoding(d, self.L_dir).to(feature.dtype).expand(*feature.shape[:-1], -1)
        rgb = self.rgb_layer(F.relu(self.dir_layer(torch.cat([feature, gd], -1))))
        return torch.cat([rgb, self.sigma_layer(h)], -1)


def make_model(cfg):
    nerf = functools.partial(NeRF, cfg.L_pos, cfg.L_dir, cfg.D, skip=cfg.skip)
    return nn.ModuleDict({"coarse": nerf(W=cfg.W_coarse or cfg.W), "fine": nerf(W=cfg.W)})


# ----------------------------------------------------------------------------- volume rendering
DELTA_INF = 1e10  # the last sample's interval reaches to infinity (it stays in fp32: > fp16's max)
SIGMA_MAX = 1e10  # sigma beyond this is opaque anyway; the cap keeps sigma*delta from inf*0 = NaN


def intervals(z_vals, rays_d, end=None):
    """delta_i = (t_{i+1} - t_i) |d|; the last reaches `end` [R, 1], or infinity (the sentinel is not scaled).
    At least fp32: the sentinel overflows fp16."""
    dtype = torch.promote_types(torch.promote_types(rays_d.dtype, z_vals.dtype), torch.float32)
    norm, z_vals = rays_d.to(dtype).norm(dim=-1, keepdim=True), z_vals.to(dtype)
    delta = (z_vals[..., 1:] - z_vals[..., :-1]).clamp(min=0.0) * norm
    last = torch.full_like(delta[..., :1], DELTA_INF) if end is None else (end - z_vals[..., -1:]).clamp(min=0.0) * norm
    return torch.cat([delta, last], -1)


def volume_render(raw, z_vals, delta, white_bkgd=False):
    """The quadrature of the paper's Eq. 3 on samples z_vals [R, N] of rays r(t) = o + t d.

        delta_i = (t_{i+1} - t_i) |d|            world-space interval (intervals(); the last one: infinite)
        alpha_i = 1 - exp(-sigma_i delta_i)
        T_i     = exp(-sum_{j<i} sigma_j delta_j) = prod_{j<i} (1 - alpha_j)
        weights = T_i alpha_i,  C = sum_i weights_i c_i  (+ (1 - sum_i weights_i) * white)
    T_i: an exclusive cumsum in log space (exact: no cumprod underflow, no 1e-10 fudge), in fp32.
    Returns rgb_map, depth, weights."""
    with torch.autocast(raw.device.type, enabled=False):
        raw, z_vals = (x.to(torch.promote_types(x.dtype, torch.float32)) for x in (raw, z_vals))
        sigma_delta = F.relu(raw[..., 3]).clamp(max=SIGMA_MAX) * delta.to(z_vals.dtype)
        alpha = -torch.expm1(-sigma_delta)
        T = torch.exp(-torch.cat([torch.zeros_like(sigma_delta[..., :1]), torch.cumsum(sigma_delta[..., :-1], -1)], -1))
        weights = T * alpha
        rgb_map = (weights[..., None] * torch.sigmoid(raw[..., :3])).sum(-2)
        acc = weights.sum(-1)
        depth = (weights * z_vals).sum(-1) / acc.clamp(min=1e-10)
        if white_bkgd:
            rgb_map = rgb_map + (1.0 - acc[..., None])
        return rgb_map, depth, weights


# ----------------------------------------------------------------------------- hierarchical sampling
class NonFiniteWeights(ValueError):
    """sample_pdf's weights hold NaN or inf: the network's density is not finite."""


def sample_pdf(bins, weights, N, det=False, u=None):
    """N samples per ray from the piecewise-constant PDF `weights` [R, B] put on the intervals
    between `bins` [R, B+1] (section 5.2), by inverse CDF at u: random, evenly spaced (det) or given."""
    if not torch.isfinite(weights).all():
        raise NonFiniteWeights("sample_pdf: weights contain NaN or inf (the network's density is not finite)")
    weights = weights.float() + 1e-5  # the paper's floor: empty bins still get samples
    cdf = torch.cumsum(weights, -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf / cdf[..., -1:]], -1)  # ends at exactly 1
    if u is None:
        shape, device = (*cdf.shape[:-1], N), cdf.device
        u = torch.linspace(0.0, 1.0, N, device=device).expand(shape) if det else torch.rand(shape, device=device)
    return interp(u, cdf, bins)


def interp(x, xp, fp):
    """np.interp row by row: through (xp, fp) [R, K] (xp non-decreasing) at x [R, N], holding the
    end values beyond the ends; on a flat stretch of xp it takes the stretch's far end."""
    idx = torch.searchsorted(xp.contiguous(), x.contiguous(), right=True)
    below, above = (idx - 1).clamp(0, xp.shape[-1] - 1), idx.clamp(max=xp.shape[-1] - 1)
    x_b, x_a, f_b, f_a = xp.gather(-1, below), xp.gather(-1, above), fp.gather(-1, below), fp.gather(-1, above)
    denom = x_a - x_b
    t = ((x - x_b) / torch.where(denom > 0, denom, torch.ones_like(denom))).clamp(0.0, 1.0)
    return f_b + t * (f_a - f_b)


# ----------------------------------------------------------------------------- render_rays
# The stretch of each ray that samples are drawn on, from s_near to s_far (floats or [R, 1]) on a sampling clock s:
# t itself for the paper's sampler; the occupancy sampler's s runs only through occupied cells, mapped to t through
# the knots (s_knots, t_knots) [R, K]; deltas are measured on the length clock w_knots [R, K] (None: s itself), whose
# last interval ends at s_end [R, 1] (None: at infinity, the paper's). viewdirs [R, 3]: the unit directions the rays
# are seen along (None: rays_d's; NDC rays keep their world ones); radius: the network sees contract(x, radius);
# cell_ids [R, K - 1]: the grid's cell of each interval between knots, where training notes what its rays saw.
SEGMENT_FIELDS = "rays_o rays_d s_near s_far s_knots t_knots s_end viewdirs w_knots radius cell_ids"
Segments = collections.namedtuple("Segments", SEGMENT_FIELDS, defaults=(None,) * 7)


def stratified(near, far, R, N, perturb, device, n=None):
    """N samples on each of R rays' [near, far] (Eq. 2): evenly spaced, or one uniform in each bin. n [R]: each
    ray's own count, 3 to N, on its [near, far]; its other N - n wait at far, where their intervals are empty."""
    t = torch.linspace(0.0, 1.0, N, device=device) if n is None else torch.arange(N, device=device) / (n[:, None] - 1)
    t = t.clamp(max=1.0)
    s = (near * (1.0 - t) + far * t).expand(R, N)
    if not perturb:
        return s
    mids = 0.5 * (s[:, 1:] + s[:, :-1])
    lower, upper = torch.cat([s[:, :1], mids], -1), torch.cat([mids, s[:, -1:]], -1)
    return lower + (upper - lower) * torch.rand_like(s)


def query_all(net, pts, viewdirs, delta):  # the paper's: the network at every sample [R, N, 3], viewdirs [R, 3]
    return net(pts, viewdirs[:, None])


def render_rays(coarse, fine, seg, N_coarse, N_fine, perturb=True, white_bkgd=True, query=query_all, counts=None):
    """Hierarchical volume sampling (section 5.2) on the rays of `seg`: the coarse network on
    N_coarse stratified samples, N_fine more from its weights by sample_pdf, the fine network on
    both sets. `query(net, pts, viewdirs, delta)`: query_all, or the occupancy grid's. counts [R]: each ray's own
    number of coarse samples, 3 to N_coarse (its fine ones in proportion); the rest wait at s_far, where their
    intervals are empty (alpha 0: the grid's query skips them)."""
    viewdirs = unit(seg.rays_d) if seg.viewdirs is None else seg.viewdirs

    def shade(net, s):
        t = s if seg.t_knots is None else interp(s, seg.s_knots, seg.t_knots)
        delta = intervals(s if seg.w_knots is None else interp(s, seg.s_knots, seg.w_knots), seg.rays_d, seg.s_end)
        pts = seg.rays_o[:, None] + seg.rays_d[:, None] * t[..., None]
        pts = pts if seg.radius is None else contract(pts, seg.radius)
        return *volume_render(query(net, pts, viewdirs, delta), t, delta, white_bkgd), t

    R, device = len(seg.rays_o), seg.rays_o.device
    s_c = stratified(seg.s_near, seg.s_far, R, N_coarse, perturb, device, counts)
    rgb_c, _, weights_c, _ = shade(coarse, s_c)
    # the PDF on the intervals between coarse midpoints, by the inner samples' weights; detached: no gradient through it
    s_mid, inner, u = 0.5 * (s_c[:, 1:] + s_c[:, :-1]), weights_c[:, 1:-1].detach(), None
    if counts is not None:  # a ray's own: its inner samples' weights, on bins that end at its own last midpoint
        inner = torch.where(torch.arange(N_coarse - 2, device=device) < counts[:, None] - 2, inner, 0.0)
        s_mid = torch.minimum(s_mid, s_mid.gather(-1, counts[:, None].long() - 2))
        j, n_f = torch.arange(N_fine, device=device), (counts[:, None] * N_fine / N_coarse).ceil()
        u = None if perturb else (j / (n_f - 1).clamp(min=1)).clamp(max=1.0)  # random: sample_pdf's own draw
    s_f = sample_pdf(s_mid, inner, N_fine, det=not perturb, u=u)
    if counts is not None:  # its n_f fine samples, random or evenly spaced in u; the others wait at far
        s_f = torch.where(j < n_f, s_f, seg.s_far)
    rgb, depth, weights, t = shade(fine, torch.sort(torch.cat([s_c, s_f], -1), -1).values)
    acc, acc_c = weights.sum(-1), weights_c.sum(-1)
    return {"rgb_c": rgb_c, "rgb": rgb, "depth": depth, "acc": acc, "acc_c": acc_c, "z_vals": t, "weights": weights}


# ----------------------------------------------------------------------------- occupancy grid: model only what is there
def ray_box(rays_o, rays_d, bound):
    """Entry and exit t of rays o + t d through the box [-bound, bound]^3 (slab method; a miss: t_in >= t_out;
    a zero direction component divides nothing by zero)."""
    zero = rays_d == 0
    d = torch.where(zero, torch.ones_like(rays_d), rays_d)
    t1, t2 = (-bound - rays_o) / d, (bound - rays_o) / d
    inf, inside = torch.full_like(rays_d, math.inf), rays_o.abs() <= bound
    t_lo = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    return t_lo.amax(-1), t_hi.amin(-1)


def occupied_clock(occupied, knots):
    """The occupied length up to each of the knots [R, K] (a clock that stands still across the empty intervals
    between them; `occupied` [R, K - 1], 0 or 1)."""
    return F.pad(torch.cumsum(occupied * knots.diff(dim=-1), -1), (1, 0))


def occupied_segments(rays_o, rays_d, viewdirs, t, s, w, grid=None, cell_ids=None, radius=None):
    """The rays [R] that cross occupied space (indices [R']) and their Segments, from their knots [R, K] in t, on the
    sampling clock s and the length clock w (both still over empty intervals), and the grid's cells of the intervals
    between them (cell_ids [R, K - 1]); and the cells of the other rays' (None without cell_ids), which they cross with
    T = 1. The last interval is infinite while the grid is full (so a ray's last sample may take the colour it lacks
    while the geometry forms, docs/results.md §24), then ends past the last."""
    kept = s[:, -1] > 0
    idx = kept.nonzero()[:, 0]
    end = None if grid is None or grid.full() else w[idx, -1:]
    lengths = None if radius is None else w[idx]  # in a box the sampling clock is the length clock
    seg = Segments(rays_o[idx], rays_d[idx], 0.0, s[idx, -1:], s[idx], t[idx], end, viewdirs[idx], lengths, radius)
    if cell_ids is None:
        return idx, seg, None
    return idx, seg._replace(cell_ids=cell_ids[idx]), cell_ids[~kept]


def sight(cell_ids, t_knots, z_vals, weights, missed=None):
    """What training rays saw, for OccupancyGrid.see: the cells they crossed (flat indices) and the T they entered
    each with. Rays [R] that cross the cells cell_ids [R, K - 1] between their knots t_knots [R, K] enter each with
    the T_i of the first of their samples z_vals [R, N] past its entry, 1 - sum_{j<i} weights_j (past all of them
    1 - acc); the rays that crossed only empty space, through the cells `missed` [R', K - 1], with T = 1."""
    T = (1 - F.pad(torch.cumsum(weights, -1), (1, 0))).gather(-1, torch.searchsorted(z_vals, t_knots)[:, :-1])
    missed = cell_ids[:0] if missed is None else missed
    return torch.cat([missed.flatten(), cell_ids.flatten()]), torch.cat([T.new_ones(missed.numel()), T.flatten()])


CULL = 8  # rendering marches the occupancy grid this many times coarser first (a 16^3 grid at 128^3)
PAD = 1024  # CPU kernels are built per shape: a batch of a new size each step is slower (docs/results.md §24)


def packed(net, pts, viewdirs, flat, N):
    """net at pts[flat] (pts [R * N, 3]: N samples a ray) as one batch padded to a multiple of PAD."""
    pad = torch.cat([flat, flat[-1:].expand(-len(flat) % PAD)])  # repeats of the last point
    return net(pts[pad], viewdirs[pad // N])[: len(flat)]


class OccupancyGrid:
    """cells^3 cells over the scene box, each a decayed running maximum of the density measured at random points in it
    (as Instant-NGP, NerfAcc) and of the transmittance T training rays entered it with (`seen`). Occupied: alpha across
    it, 1 - exp(-sigma size), above thresh and that T >= sight (all cells, before the first update); elsewhere
    sigma is 0. A cell is named by its flat index (i * cells + j) * cells + k. ball: over contracted space, which fills
    the ball of radius `bound`: no ray enters a cell wholly outside it, and it stays empty."""

    STATE = ("density", "occupied", "seen")  # what a checkpoint holds of a grid, beside its size

    def __init__(self, bound, cells, device, ball=False):
        self.bound, self.cells, self.density = bound, cells, torch.zeros(cells**3, device=device)
        near = (((torch.arange(cells, device=device) + 0.5) * 2 / cells - 1).abs() - 1 / cells).clamp(min=0)
        reach = (near[:, None, None] ** 2 + near[:, None] ** 2 + near**2).flatten() < 1  # nearest points, in bounds
        self.seen = (reach if ball else torch.ones_like(reach)).float()
        self.occupied = self.seen > 0

    def cell(self, pts):  # an axis at a time, in int32 (512^3 fits): the march's hot spot (docs/results.md §17)
        scale, flat = self.cells / (2 * self.bound), 0
        for x in pts.unbind(-1):
            flat = flat * self.cells + ((x + self.bound) * scale).floor().clamp(0, self.cells - 1).int()
        return flat.long()

    def lookup(self, pts):
        return self.occupied[self.cell(pts)] & (pts.abs() <= self.bound).all(-1)

    def full(self):  # every cell occupied (read as bytes: a bool tensor's all() is slow, and it runs every step)
        return bool(self.occupied.view(torch.uint8).min())

    def march(self, rays_o, rays_d, near, far):
        """Each ray's [near, far] ([R, 1]) cut where it crosses a face of the cells, so that every piece
        lies in one cell, occupied or not (by its midpoint's cell: exact, no occupied length skipped): the
        knots t [R, K], s [R, K], the occupied length up to each (a clock), and the cells of the pieces
        [R, K - 1]. Along each axis, the faces from the one at or before near to the one at or after far, as many
        on each ray as the most any ray needs (the others clamped to near or far: pieces of length 0)."""
        faces = torch.linspace(-self.bound, self.bound, self.cells + 1, device=rays_o.device)
        ends = rays_o[..., None] + rays_d[..., None] * torch.cat([near, far], -1)[:, None]  # [R, 3, 2]
        u = (ends + self.bound) * (self.cells / (2 * self.bound))  # in cells: face j at u = j
        first, last = u.amin(-1).floor(), u.amax(-1).ceil()
        width = min(int((last - first).max()) + 1 if len(u) else 1, self.cells + 1)
        window = faces.unfold(0, width, 1)[first.clamp(0, self.cells + 1 - width).long()]  # [R, 3, width]
        d = torch.where(rays_d == 0, torch.ones_like(rays_d), rays_d)[..., None]  # along a face's plane: crosses none
        t = ((window - rays_o[..., None]) / d).masked_fill(rays_d[..., None] == 0, 0.0)
        t = torch.cat([near, far, t.flatten(1).clamp(near, far)], -1).sort(dim=-1, stable=True).values  # stable: faster
        mid = 0.5 * (t[:, 1:] + t[:, :-1])
        pts = (rays_o.T[..., None] + rays_d.T[..., None] * mid).movedim(0, -1)  # [R, K - 1, 3] stored as cell reads it
        cell_ids = self.cell(pts)
        return t, occupied_clock(self.occupied[cell_ids], t), cell_ids

    def coarser(self, factor):
        """The grid `factor` times coarser (cells divisible by it), a cell occupied where any of its own is."""
        n = self.cells // factor
        grid = OccupancyGrid(self.bound, n, self.occupied.device)
        grid.occupied = self.occupied.view(n, factor, n, factor, n, factor).any(5).any(3).any(1).flatten()
        return grid

    def segments(self, rays_o, rays_d, viewdirs, near, far, training=False):
        """occupied_segments of rays [R] on march's clock s: samples land in occupied space only, and intervals on s
        leave out the empty stretches. Rendering marches the grid CULL times coarser first (if CULL divides its
        cells): only rays that cross its occupied cells march this one, and only from the first of them to the end of
        the last, where the clock changes (the same images to the bit, faster: docs/results.md §18). Training marches
        every ray through the whole box: its sight needs each cell a ray crosses."""
        t_in, t_out = ray_box(rays_o, rays_d, self.bound)
        t_in, t_out = t_in.clamp(min=near), t_out.clamp(max=far)
        idx = (t_in < t_out).nonzero()[:, 0]
        t_in, t_out = t_in[idx, None], t_out[idx, None]
        if not training and self.cells % CULL == 0:
            t, s, _ = self.coarser(CULL).march(rays_o[idx], rays_d[idx], t_in, t_out)
            occupied = s.diff(dim=-1) > 0
            hit = occupied.any(-1)
            first = torch.where(occupied, t[:, :-1], math.inf).amin(-1, keepdim=True)[hit]
            last = torch.where(occupied, t[:, 1:], -math.inf).amax(-1, keepdim=True)[hit]
            idx, t_out = idx[hit], t_out[hit]
            t, s, _ = self.march(rays_o[idx], rays_d[idx], first, last)
            t, s, cell_ids = torch.cat([t, t_out], -1), torch.cat([s, s[:, -1:]], -1), None  # empty on to the exit
        else:
            t, s, cell_ids = self.march(rays_o[idx], rays_d[idx], t_in, t_out)
        kept, seg, missed = occupied_segments(rays_o[idx], rays_d[idx], viewdirs[idx], t, s, s, self, cell_ids)
        return idx[kept], seg, missed

    def query(self, net, pts, viewdirs, delta, T_min=0.0, span=None):
        """The network at the occupied samples, packed, `span` samples of each ray at a time (None: all), front
        to back: a ray stops once T_i < T_min (rendering's early termination; training's is 0)."""
        R, N = pts.shape[:2]
        span, raw = span or N, pts.new_zeros(R, N, 4)  # samples not queried: sigma 0, no contribution
        occupied = self.lookup(pts) & (delta > 0)  # an empty interval has alpha 0 whatever sigma is
        log_T, log_T_min = pts.new_zeros(R), math.log(T_min) if T_min > 0 else -math.inf
        for k in range(0, N, span):
            m = occupied[:, k : k + span] & (log_T > log_T_min)[:, None]
            flat = m.flatten().nonzero()[:, 0]  # the network runs even on none: every weight gets its gradient
            sub = pts[:, k : k + span].reshape(-1, 3)
            raw[flat // m.shape[1], k + flat % m.shape[1]] = packed(net, sub, viewdirs, flat, m.shape[1]).float()
            if T_min > 0:
                log_T = log_T - (F.relu(raw[:, k : k + span, 3]) * delta[:, k : k + span]).sum(-1)
        return raw

    @torch.no_grad()
    def see(self, cell_ids, T):
        """Note in the cells cell_ids [n] (flat indices) the T [n] that training rays entered them with (sight)."""
        self.seen.scatter_reduce_(0, cell_ids, T, "amax")

    @torch.no_grad()
    def measure(self, density_fn, ids, chunk=16384):
        """sigma at one uniformly random point in each cell of `ids` (flat indices) [len(ids)], `chunk` points a pass
        (smaller passes are faster on a CPU, for the same sigma: docs/results.md §19)."""
        n = self.cells
        ijk = torch.stack([ids // n**2, ids // n % n, ids % n], -1)
        pts = (ijk + torch.rand(ijk.shape, device=ijk.device)) * (2 * self.bound / n) - self.bound
        sigma = [F.relu(density_fn(pts[k : k + chunk]).float()) for k in range(0, len(pts), chunk)]
        return torch.cat(sigma) if sigma else pts.new_zeros(0)

    def update(self, ids, sigma, decay, thresh, sight):
        """Every cell's density decays (a cell the scene no longer holds fades, measured or not, as in Instant-NGP), as
        does the T rays entered it with; the cells of `ids` keep the larger of that and their new measurement `sigma`;
        occupied: dense and in sight (the rule and `sight` chosen on lego's val views, docs/results.md §14, §15)."""
        self.density *= decay
        self.seen *= decay  # in sight: a ray entered it with T >= sight within the last 76 updates (0.02, 0.95)
        self.density.scatter_reduce_(0, ids, sigma, "amax")  # measured twice: the larger, whatever the writes' order
        alpha = torch.mul(self.density, -2 * self.bound / self.cells).expm1_().neg_()  # in place: cells^3 of them
        # below the mean too: while all density is low the densest stay, and a grid that measured nothing stays full
        self.occupied = (alpha >= min(thresh, alpha.mean().item())) & (self.seen >= sight)

    def state_dict(self):
        return {"bound": self.bound, "cells": self.cells, **{k: getattr(self, k) for k in self.STATE}}

    def load_state_dict(self, state):
        if (state["bound"], state["cells"]) != (self.bound, self.cells):
            theirs, ours = f"{state['cells']}^3 cells in +-{state['bound']}", f"{self.cells}^3 in +-{self.bound}"
            raise ValueError(f"grid of {theirs}, not {ours}")
        state = {"seen": torch.ones_like(self.seen), **state}  # saved before the record was: every cell in sight
        for k in self.STATE:
            getattr(self, k).copy_(state[k])


SWEEPS, SWEEP_EVERY = 4, 16  # the warm-up's full sweeps of the grid, one each this many updates


def cells_to_measure(grid, it, cfg):
    """The cells (flat indices) the grid measures after iteration `it`, every occ_every from occ_warmup on (None
    between), and the edge, in cells, of the blocks measured at one point for all their cells (1: each cell at its
    own): all of them at the first update and every SWEEP_EVERY-th up to SWEEPS of them (while the geometry forms,
    a cell judged empty has no gradient to come back by), the first SWEEPS - 1 by blocks of occ_block^3 (8x
    cheaper at 2 while the density is young; the last finds what they missed of what is thinner than a block),
    else 1/64 of them plus as many occupied (docs/results.md chose this on lego's val views), drawn from (seed, it):
    every process picks the same cells."""
    first = cfg.occ_warmup or cfg.occ_every
    if it < first or (it - first) % cfg.occ_every:
        return None, 1
    n, device, update = grid.cells**3, grid.density.device, (it - first) // cfg.occ_every
    if update in range(0, SWEEPS * SWEEP_EVERY, SWEEP_EVERY):
        return torch.arange(n, device=device), cfg.occ_block if update < (SWEEPS - 1) * SWEEP_EVERY else 1
    g = torch.Generator(device).manual_seed(cfg.seed * 1_000_003 + it)
    occ, k = grid.occupied.nonzero()[:, 0], max(1, n // 64)
    uniform = torch.randint(n, (k,), device=device, generator=g)
    picked = torch.cat([uniform, occ[torch.randint(len(occ), (k,), device=device, generator=g)] if len(occ) else occ])
    return picked, 1


# ----------------------------------------------------------------------------- unbounded scenes: space contracted
def contract(x, radius):
    """mip-NeRF 360's contraction (Barron et al., 2022, Eq. 10) of points x [..., 3]: x where |x| <= r, else
    (2 - r / |x|) r x / |x|. The ball of radius r (the object, the cameras) is kept as it is, and all space beyond
    goes into the shell r < |x'| < 2r at a depth linear in disparity r / |x|: a wall ten radii away and the sky take
    a few cells, the object all the grid's and the encoding's resolution. C1 at |x| = r, monotone in |x|."""
    n = x.norm(dim=-1, keepdim=True).clamp(min=radius)  # inside the ball n = r, and the formula is x
    return (2 - radius / n) * (radius / n) * x


def ray_clock(t, t_r, inverse=False):
    """The sampling clock of a ray that leaves the ball at t_r: s = t up to t_r, then t_r (2 - t_r / t), linear in
    disparity as contract is, C1 at t_r, 2 t_r at infinity (inverse: t of s)."""
    if inverse:
        return torch.where(t <= t_r, t, t_r**2 / (2 * t_r - t.clamp(min=t_r)).clamp(min=1e-6 * t_r))
    return torch.where(t <= t_r, t, t_r * (2 - t_r / t.clamp(min=t_r)))


def contracted_segments(rays_o, rays_d, viewdirs, near, far, radius, knots, grid=None):
    """As grid.segments, for a contracted scene: `knots` knots even on ray_clock from near to far, so that samples
    spread evenly inside the ball and in disparity beyond it (about half of them there, as mip-NeRF 360's); an
    interval is occupied where the grid over the contracted cube holds its midpoint (all are without a grid). The
    sampling clock runs through occupied intervals, the length clock w_knots measures them in the world."""
    b, dd = (rays_o * rays_d).sum(-1, keepdim=True), (rays_d * rays_d).sum(-1, keepdim=True)
    disc = b**2 - dd * ((rays_o * rays_o).sum(-1, keepdim=True) - radius**2)
    t_r = torch.where(disc > 0, (disc.clamp(min=0).sqrt() - b) / dd, 0).clamp(min=near)  # leaves the ball (or misses)
    s_near, s_far = (ray_clock(torch.full_like(t_r, v), t_r) for v in (near, far))
    s = s_near + (s_far - s_near) * torch.linspace(0.0, 1.0, knots, device=rays_o.device)
    t = ray_clock(s, t_r, inverse=True)
    mid = rays_o[:, None] + rays_d[:, None] * (0.5 * (t[:, 1:] + t[:, :-1]))[..., None]
    # the grid lies over contracted space: within 2 radii, its bound
    cell_ids = None if grid is None else grid.cell(contract(mid, radius))
    occupied = 1.0 if grid is None else grid.occupied[cell_ids]
    s, w = occupied_clock(occupied, s), occupied_clock(occupied, t)
    return occupied_segments(rays_o, rays_d, viewdirs, t, s, w, grid, cell_ids, radius)


def make_grid(cfg, device):  # the occupancy sampler's grid, over the contracted cube in a contracted scene
    ball = cfg.scene_space == "contract"
    return OccupancyGrid(cfg.bound, cfg.occ_res, device, ball) if cfg.sampler == "occupancy" else None


# ----------------------------------------------------------------------------- rendering batches and images
RENDER_SPAN = 8  # rendering queries a ray's samples this many at a time, front to back, to stop it once opaque
# what render_batch needs of a run's Config (sampling): samples per ray, the stretch [near, far] of each ray, the
# white background, rendering's early stop, the grid's cells per side, in a contracted scene the ball's radius, and
# the coarse samples a ray takes per occupied cell it crosses
Sampling = collections.namedtuple("Sampling", "N_coarse N_fine near far white_bkgd T_min occ_res radius occ_samples")


def sampling(cfg):
    radius = cfg.bound / 2 if cfg.scene_space == "contract" else None  # the contracted cube is twice the ball
    how = cfg.N_coarse, cfg.N_fine, cfg.near, cfg.far, cfg.white_bkgd, cfg.T_min, cfg.occ_res, radius, cfg.occ_samples
    return Sampling(*how)


def render_batch(model, rays_o, rays_d, viewdirs, how, grid=None, training=False):
    """The sampler of `how` (Sampling) on rays [R, 3] seen along viewdirs: training's random samples (and the
    rays' sight, for the grid), or rendering's with early stops."""
    kw = dict(N_coarse=how.N_coarse, N_fine=how.N_fine, perturb=training, white_bkgd=how.white_bkgd)
    if how.radius is not None:  # the grid, if any, over the contracted cube
        knots = 2 * (how.occ_res if grid is None else grid.cells) + 1  # intervals of about half a cell's clock
        ray_args = rays_o, rays_d, viewdirs, how.near, how.far, how.radius, knots
        idx, seg, missed = contracted_segments(*ray_args, grid)
    elif grid is None:
        seg = Segments(rays_o, rays_d, how.near, how.far, viewdirs=viewdirs)
        return render_rays(model["coarse"], model["fine"], seg, **kw)
    else:
        idx, seg, missed = grid.segments(rays_o, rays_d, viewdirs, how.near, how.far, training)
    stops = {} if training else dict(T_min=how.T_min, span=RENDER_SPAN)  # rendering's early stops
    query = query_all if grid is None else lambda *args: grid.query(*args, **stops)
    if how.occ_samples and grid is not None:  # samples by the occupied cells a ray crosses (about, beyond the ball)
        cells = seg.s_far[:, 0] * seg.rays_d.norm(dim=-1) * (grid.cells / (2 * grid.bound))
        kw["counts"] = (cells * how.occ_samples).ceil().clamp(3, how.N_coarse)
    out = render_rays(model["coarse"], model["fine"], seg, query=query, **kw)
    z_vals, weights = out.pop("z_vals"), out.pop("weights")
    bg = 1.0 if how.white_bkgd else 0.0  # the colour of the rays not rendered; their depth and acc are 0
    unrendered = lambda v: v.new_full((len(rays_o), *v.shape[1:]), bg if v.ndim == 2 else 0.0)
    out = {k: unrendered(v).index_put((idx,), v) for k, v in out.items()}
    if training and grid is not None:
        out["sight"] = sight(seg.cell_ids, seg.t_knots, z_vals, weights, missed)
    return out


@torch.no_grad()
def render_image(model, camera, c2w, cfg, dtype, grid=None):
    """The view from c2w, in chunks of cfg.chunk rays: rgb [H, W, 3], depth and acc [H, W] on the CPU."""
    rays = get_rays(camera.height, camera.width, camera.focal, c2w, camera.center, camera.dist)
    rays_o, rays_d = (r.reshape(-1, 3) for r in rays)
    rays_o, rays_d, viewdirs = scene_rays(rays_o, rays_d, camera, cfg)
    parts, how = [], sampling(cfg)
    with autocast(rays_o.device, dtype):
        for k in range(0, len(rays_o), cfg.chunk):
            part = slice(k, k + cfg.chunk)
            out = render_batch(model, rays_o[part], rays_d[part], viewdirs[part], how, grid)
            parts.append(torch.cat([out["rgb"], out["depth"][:, None], out["acc"][:, None]], -1).float().cpu())
    image = torch.cat(parts).reshape(camera.height, camera.width, 5)
    return image[..., :3].clamp(0, 1), image[..., 3], image[..., 4]


# ----------------------------------------------------------------------------- data
def scene_rays(rays_o, rays_d, camera, cfg):
    """Rays in the scene's space, and the unit directions they are seen along (the world rays': NDC keeps
    them): NDC rays for a forward-facing scene, the world rays otherwise."""
    viewdirs = unit(rays_d)
    if cfg.scene_space == "ndc":
        rays_o, rays_d = ndc_rays(rays_o, rays_d, camera.ndc)
    return rays_o, rays_d, viewdirs


def ndc_reach(views):
    """The largest |x'| or |y'| of the views' rays in NDC between the near plane and infinity (t' in [0, 1]): NDC
    rays are straight, so their ends reach farthest. The mean camera's reach 1 (its image edges); a view turned
    from it, or moved, sees beyond: the NDC box must hold what the views see, not only the mean camera's cube."""
    cam, reach = views.camera, 1.0
    for k in range(len(views.poses)):
        view = view_camera(cam, k)
        rays_o, rays_d = get_rays(cam.height, cam.width, view.focal, views.poses[k], view.center, view.dist)
        o, d = ndc_rays(rays_o.reshape(-1, 3), rays_d.reshape(-1, 3), cam.ndc)
        reach = max(reach, torch.cat([o, o + d])[:, :2].abs().max().item())
    return reach


def sample_batch(views, n, device, crop_frac=None):
    """n random pixels of the training images (of their central crop_frac, if given): rays, colours, alphas."""
    n_images, height, width = views.images.shape[:3]
    img = torch.randint(n_images, (n,), device=device)
    if crop_frac is None:
        j, i = torch.randint(height, (n,), device=device), torch.randint(width, (n,), device=device)
    else:
        dh, dw = max(1, int(height / 2 * crop_frac)), max(1, int(width / 2 * crop_frac))
        j = height // 2 - dh + torch.randint(2 * dh, (n,), device=device)
        i = width // 2 - dw + torch.randint(2 * dw, (n,), device=device)
    cam, dist = views.camera, None if views.camera.dist is None else views.camera.dist[img]
    rays_o, rays_d = pixel_rays(i.float(), j.float(), cam.focal[img], cam.center[img], views.poses[img], dist)
    return rays_o, rays_d, views.images[img, j, i].float(), views.alphas[img, j, i].float()


# ----------------------------------------------------------------------------- device and precision
def pick_device(name):
    """cuda, then mps, then cpu for "auto"; under torchrun, the GPU of the local rank, or the CPU."""
    available = {"cuda": torch.cuda.is_available(), "mps": torch.backends.mps.is_available(), "cpu": True}
    if name != "auto" and not available[name]:
        raise runtime.UserError(f"device {name!r} was asked for but is not available here")
    device = torch.device(name if name != "auto" else next(k for k, ok in available.items() if ok))
    if runtime.under_torchrun() and device.type == "mps":
        raise runtime.UserError("torchrun runs one process a CUDA GPU, or CPU processes: use --device cpu with MPS")
    if runtime.under_torchrun() and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    return device


PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
PRECISION_NAMES = {dtype: name for name, dtype in PRECISIONS.items()}
BF16_GAIN = 1.25  # auto trains a CPU in bf16 only where its products run at least this much faster than in fp32


def pick_precision(name, device, width=256):
    """The MLP's autocast dtype (None: fp32), and why; encoding, rendering, sampling and the loss stay fp32.
    auto: fp16 on CUDA (with the GradScaler), bf16 on MPS, and on a CPU bf16 only where it is native (AVX-512
    BF16, AMX, Arm's BF16): elsewhere it is emulated, several times slower than fp32. Native where PyTorch reads
    it in the CPU's flags (x86) or where bf16 measures faster (bf16_speedup: any CPU, whatever it reports)."""
    if name != "auto":
        return PRECISIONS[name], "as asked"
    if device.type in ("cuda", "mps"):
        return (torch.float16 if device.type == "cuda" else torch.bfloat16), f"auto on {device.type}"
    native, gain = native_bf16(), bf16_speedup(width)
    faster = f"{gain:.1f}x faster" if gain >= 1 else f"{1 / gain:.1f}x slower"
    why = f"auto: bf16 measured {faster} than fp32 on this CPU{', which has native bf16' if native else ''}"
    return (torch.bfloat16 if native or gain >= BF16_GAIN else None), why


def native_bf16():  # AVX-512 BF16 or AMX, as PyTorch reads an x86 CPU's flags (its private helpers, where it has them)
    return any(getattr(torch.cpu, f, lambda: False)() for f in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))


@functools.lru_cache
def bf16_speedup(width, points=1024, rounds=3, clock=time.perf_counter):
    """fp32's time over bf16 autocast's for one of the MLP's layers (width x width, forward and backward) on
    `points` points: on one thread, the two in turns, the best of `rounds` of each after a warm-up, once a
    process. A busy machine slows some of the tries, and two threads wait on the slower; the best of each on
    one thread is what the core computes (a fraction of a second where bf16 is emulated)."""
    g = torch.Generator().manual_seed(0)  # the run's own random state is not touched
    x, weight = torch.randn(points, width, generator=g), torch.randn(width, width, generator=g).requires_grad_()
    times, threads = {None: [], torch.bfloat16: []}, torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(rounds + 1):
            for dtype, tries in times.items():
                t0 = clock()
                with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
                    F.linear(x, weight).float().sum().backward()
                tries.append(clock() - t0)
    finally:
        torch.set_num_threads(threads)
    return min(times[None][1:]) / min(times[torch.bfloat16][1:])


def autocast(device, dtype):
    return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


def sync(device):  # GPU time is read from the clock only once the queued work is done
    if device.type in ("cuda", "mps"):
        getattr(torch, device.type).synchronize()


# ----------------------------------------------------------------------------- EMA and LR schedule
class EMA:
    """Exponential moving average of the weights, with the decay ramped up as min(decay, (1 + n)
    / (10 + n)) after n updates: a short run's is not dominated by the initialisation."""

    def __init__(self, model, decay):
        self.decay, self.n, self.shadow = decay, 0, copy.deepcopy(model).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, model):
        self.n += 1
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for s, p in zip(self.shadow.parameters(), model.parameters()):
            s.lerp_(p.detach().float(), 1.0 - d)

    def state_dict(self):
        return {"n": self.n, "shadow": self.shadow.state_dict()}

    def load_state_dict(self, state):
        self.n = state["n"]
        self.shadow.load_state_dict(state["shadow"])


def get_lr(i, lr, warmup_iters, lr_decay):
    """Iteration i's: a linear warm-up to lr, times a decay of 10x every lr_decay thousand iterations (the paper's)."""
    warmup = min(1.0, (i + 1) / warmup_iters) if warmup_iters > 0 else 1.0
    return lr * warmup * 0.1 ** (i / (lr_decay * 1000))


# ----------------------------------------------------------------------------- metrics
def mse_to_psnr(mse):  # of images in [0, 1]; the floor keeps two equal images finite
    return -10.0 * math.log10(max(mse, 1e-10))


def psnr(img, gt):
    return mse_to_psnr(F.mse_loss(img.float(), gt.float()).item())


def ssim(img, gt):
    """SSIM (Wang et al., 2004): 11x11 Gaussian window, sigma 1.5 (smaller if the image is), K1 =
    0.01, K2 = 0.03. In float64 on the CPU (MPS has no float64): the variances are differences of nearly
    equal moments."""
    x, y = (t.detach().to("cpu", torch.float64).permute(2, 0, 1)[:, None] for t in (img, gt))  # [3, 1, H, W]
    size = min(11, *(n - 1 + n % 2 for n in x.shape[-2:]))
    g = torch.exp(-((torch.arange(size, dtype=torch.float64) - size // 2) ** 2) / (2 * 1.5**2))
    win = (g[:, None] * g[None, :] / g.sum() ** 2)[None, None]
    mu_x, mu_y, xx, yy, xy = (F.conv2d(t, win) for t in (x, y, x * x, y * y, x * y))
    var_x, var_y, cov = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return s.mean().item()


# ----------------------------------------------------------------------------- checkpoints, logs, images, video
def append_metrics(run, record):
    if runtime.rank() == 0:  # one log for all processes
        with open(os.path.join(run.dir, "metrics.jsonl"), "a") as f:
            f.write(json.dumps({"iter": run.it, "time": run.train_time, **record}) + "\n")


def trim_metrics(folder, it):
    """Drop the records after iteration `it` and lines cut short: a resumed run logs them again."""
    path, keep = os.path.join(folder, "metrics.jsonl"), []
    if os.path.exists(path):
        for line in open(path):
            with contextlib.suppress(ValueError, KeyError, TypeError):
                keep += [line] if json.loads(line)["iter"] <= it else []
        runtime.write_text(path, "".join(keep))


def load_checkpoint(path, overrides=None):
    """A checkpoint, and its run's own config with any overrides (from the command line), checked."""
    if not os.path.isfile(path):
        raise runtime.UserError(f"checkpoint {path} not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        why = f"({type(e).__name__}): is it a truncated or foreign file?"
        raise runtime.UserError(f"checkpoint {path} cannot be read {why}") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("config"), dict) or "iter" not in ckpt:
        raise runtime.UserError(f"checkpoint {path} holds no mini-NeRF config: is it another program's?")
    try:
        cfg = Config(**{**ckpt["config"], **(overrides or {})})
    except TypeError as e:  # a field this Config does not have
        raise runtime.UserError(f"checkpoint {path} holds no mini-NeRF config ({e})") from None
    check_config(cfg)
    return ckpt, cfg


def load_parts(path, ckpt, parts):
    """Each of `parts` (name: an object with load_state_dict, or None: none) from the checkpoint's ckpt[name];
    one that does not fit its config is the user's error, naming the checkpoint."""
    for name, part in parts.items():
        try:
            if part is not None:
                part.load_state_dict(ckpt[name])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            if name == "grid":
                raise runtime.UserError(f"{path} holds no occupancy grid that fits its config ({e})") from None
            first = (str(e).splitlines() or [type(e).__name__])[0]
            raise runtime.UserError(
                f"checkpoint {path} does not match the architecture of its config: {first}"
            ) from None


Restored = collections.namedtuple("Restored", "cfg model grid iter device dtype")


def restore(path, overrides=None):
    """What eval and render start from: a run's EMA networks and grid, built from its own config, not today's Config."""
    ckpt, cfg = load_checkpoint(path, overrides)
    device, ema = pick_device(cfg.device), EMA(make_model(cfg), 0.0)
    grid = make_grid(cfg, device)
    load_parts(path, ckpt, {"ema": ema, "grid": grid})
    dtype = pick_precision(cfg.precision, device, cfg.W)[0]
    return Restored(cfg, ema.shadow.to(device), grid, ckpt["iter"], device, dtype)


def to_uint8(img):
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()


VIDEO_FRAMES, VIDEO_FPS = 24, 24  # the orbit videos made during training
RENDER_FRAMES = 120  # render's video, and the viewer's render path


def save_video(path, frames, fps):
    if runtime.rank() == 0:  # the first process writes it
        # H.264 in yuv420p needs even sizes: odd ones repeat their last row / column
        height, width = frames[0].shape[:2]
        frames = [np.pad(f, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge") for f in frames]
        runtime.write_atomic(path, lambda tmp: imageio.mimwrite(tmp, frames, fps=fps, quality=8, macro_block_size=1))


def save_image(path, img):
    runtime.write_atomic(path, lambda tmp: imageio.imwrite(tmp, to_uint8(img)))


# ----------------------------------------------------------------------------- train / eval / render
class Run:
    """A training run: settings, data, networks, optimiser, grid and progress (`saved`: the newest checkpoint's
    iteration). `nets` are what the step calls: under torchrun, DDP wrappers that average the gradients."""

    def __init__(self, cfg, resume=None):
        """A fresh run, or the one of the checkpoint `resume` where it stopped."""
        check_config(cfg)
        rank, world = runtime.rank(), runtime.world_size()
        if cfg.batch_rays % world:  # the batch of all processes together
            raise runtime.UserError(f"batch_rays must divide by the {world} processes, got {cfg.batch_rays}")
        self.device = pick_device(cfg.device)
        self.dtype, self.precision = pick_precision(cfg.precision, self.device, cfg.W)
        if world > 1 and runtime.agree([self.dtype is None], self.device)[0] and self.dtype is not None:  # one for all
            self.dtype, self.precision = None, "auto: another process measured bf16 slower"
        box, (cfg, self.scene) = cfg.bound, scenes.resolve(cfg)
        views = scenes.load_views(cfg, scenes.train_split(cfg))
        if cfg.scene_space == "ndc" and not box:  # the NDC box out to what the training rays see (ndc_reach)
            cfg = replace(cfg, bound=ndc_reach(views))
        self.cfg = cfg = replace(cfg, res=views.camera.width)  # what the scene decided goes into the checkpoints
        # the training images held once, in half precision; rays made per batch, not cached per pixel
        images, alphas = (x.to(self.device, torch.float16) for x in (views.images, views.alphas))
        cam = views.camera  # each view's intrinsics and lens, indexed by the batch's views on the device
        per_view = {k: getattr(cam, k) for k in ("focal", "center", "dist") if getattr(cam, k) is not None}
        poses, camera = views.poses.to(self.device), cam._replace(**{k: v.to(self.device) for k, v in per_view.items()})
        self.train_views = views._replace(images=images, alphas=alphas, poses=poses, camera=camera, depths=None)
        self.random_bkgd = cfg.random_bkgd and bool((views.alphas < 1).any())  # a photograph's background is its own
        self.holdout_views = scenes.load_views(cfg, cfg.holdout, skip=cfg.testskip)
        torch.manual_seed(cfg.seed)
        self.model = make_model(cfg).to(self.device)
        self.nets = runtime.parallel(self.model, self.device)
        self.ema = EMA(self.model, cfg.ema_decay)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, betas=(0.9, 0.999), eps=1e-7)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.dtype == torch.float16)
        self.grid = make_grid(cfg, self.device)
        self.dir = os.path.join(cfg.out_dir, cfg.run_name or os.path.basename(os.path.normpath(cfg.scene_dir)))
        self.it, self.train_time, self.saved = 0, 0.0, -1
        torch.manual_seed(cfg.seed + rank)  # each process draws its own rays
        if resume:
            self.resume(resume)
        os.makedirs(self.dir, exist_ok=True)
        held = sorted(f for f in os.listdir(self.dir) if f == "latest.pt" or f.startswith("ckpt_"))
        if held and not resume:  # a new run never overwrites one that saved a checkpoint
            again = f"continue it with --resume {os.path.join(self.dir, held[-1])}, or another --run_name"
            raise runtime.UserError(f"{self.dir} already holds a run: {again}")
        if rank == 0:  # the log after the checkpoint (all of it, for a new run) goes, and dead processes' temporaries
            runtime.remove_stale_temporaries(self.dir)
            trim_metrics(self.dir, self.it)

    def resume(self, path):
        """Where `path` stopped, in its folder: weights, EMA, optimiser, scaler, grid, random states."""
        rank, world, device = runtime.rank(), runtime.world_size(), self.device
        self.dir = os.path.dirname(path) or "."
        self.cfg.out_dir, self.cfg.run_name = os.path.split(os.path.abspath(self.dir))
        state, _ = load_checkpoint(path, asdict(self.cfg))  # with this run's config, checked already
        load_parts(path, state, self.parts())
        self.it, self.train_time, self.saved = state["iter"], state.get("train_time", 0.0), state["iter"]
        rngs = state.get("rng", [])  # one per process
        if len(rngs) == world:  # the random states, CPU and device: it draws the rays it would have
            torch.set_rng_state(rngs[rank]["cpu"])
            if device.type != "cpu" and device.type in rngs[rank]:
                getattr(torch, device.type).set_rng_state(rngs[rank][device.type])
        else:  # written by another number of processes: new draws
            torch.manual_seed(self.cfg.seed + rank + self.it)

    def save(self):
        """ckpt_<iter>.pt of the whole run, and latest.pt a copy of it, by the first process."""
        if not all(torch.isfinite(p).all() for p in [*self.model.parameters(), *self.ema.shadow.parameters()]):
            why = f"non-finite weights, checkpoint not written; {runtime.FINITE}"
            raise runtime.NonFiniteError(f"iteration {self.it}: {why}")
        rng = runtime.gathered(self.rng_state())  # one per process
        path, latest = os.path.join(self.dir, f"ckpt_{self.it:06d}.pt"), os.path.join(self.dir, "latest.pt")
        if runtime.rank() == 0:
            state = {"iter": self.it, "train_time": self.train_time, "config": asdict(self.cfg), "rng": rng}
            state.update({k: part.state_dict() for k, part in self.parts().items() if part is not None})
            try:
                runtime.write_atomic(path, lambda tmp: torch.save(state, tmp))
                runtime.write_atomic(latest, lambda tmp: shutil.copyfile(path, tmp))
            except OSError as e:  # a full disk or a read-only folder: the newest checkpoint is intact
                why = f"cannot write {path} ({e.strerror or e}){self.hint()}"
                raise runtime.RunError(f"iteration {self.it}: {why}") from None
        self.saved = self.it

    def parts(self):  # what a checkpoint holds of the run beside its progress (the grid: None with no grid)
        return dict(model=self.model, ema=self.ema, optimizer=self.opt, scaler=self.scaler, grid=self.grid)

    def rng_state(self):  # this process's random states, CPU and device
        kind = self.device.type
        return {"cpu": torch.get_rng_state(), **({} if kind == "cpu" else {kind: getattr(torch, kind).get_rng_state()})}

    def save_unsaved(self):
        if self.saved < self.it:
            self.save()

    def hint(self):
        latest = os.path.join(self.dir, "latest.pt")
        if self.saved < 0:
            return "; no checkpoint was written yet"
        return f"; {latest} holds iteration {self.saved}: resume with python nerf_single.py train --resume {latest}"


def train_step(run, i):
    """Iteration i: one step of Adam on L = |C_c - C|^2 + |C_f - C|^2 (Eq. 6, means over a batch of random rays, each
    process its share; with random_bkgd, truth and renders on one random colour a ray where the images have alpha);
    the grid notes what the rays saw. Returns (loss, the fine error on the images' own background, lr)."""
    cfg, lr = run.cfg, get_lr(i, run.cfg.lr, run.cfg.warmup_iters, run.cfg.lr_decay)
    for g in run.opt.param_groups:
        g["lr"] = lr
    crop = cfg.precrop_frac if i < cfg.precrop_iters and cfg.precrop_frac < 1 else None
    rays_o, rays_d, target, alpha = sample_batch(
        run.train_views, cfg.batch_rays // runtime.world_size(), run.device, crop
    )
    rays_o, rays_d, viewdirs = scene_rays(rays_o, rays_d, run.train_views.camera, cfg)
    with runtime.together(run.device, not_finite=NonFiniteWeights):  # every process stops at the same point
        with autocast(run.device, run.dtype):
            out = render_batch(run.nets, rays_o, rays_d, viewdirs, sampling(cfg), run.grid, training=True)
        rgb, rgb_c = out["rgb"].float(), out["rgb_c"].float()
        shown = F.mse_loss(rgb.detach(), target)  # on the images' own background, as the held-out views are scored
        if run.random_bkgd:  # truth and renders put on one random colour a ray: density a white background hid costs
            bg = torch.rand_like(target) - scenes.background(cfg)  # the colour, less the one composited
            target = target + (1 - alpha[:, None]) * bg
            rgb, rgb_c = rgb + (1 - out["acc"][:, None]) * bg, rgb_c + (1 - out["acc_c"][:, None]) * bg
        loss = F.mse_loss(rgb_c, target) + F.mse_loss(rgb, target)
    if runtime.agree([not torch.isfinite(loss)], run.device)[0]:  # before the backward's all-reduce
        whose = f"is {loss.item()}" if not torch.isfinite(loss) else "of another process is not finite"
        why = f"the loss {whose}; the network's output overflowed ({runtime.OVERFLOW}); {runtime.FINITE}"
        raise runtime.NonFiniteError(f"iteration {i + 1}: {why}", agreed=True)
    if run.grid is not None:
        run.grid.see(*out["sight"])
    run.opt.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    if not run.scaler.is_enabled():  # with fp16 the GradScaler skips steps with inf gradients and lowers its scale
        grads = [p.grad.norm() for p in run.model.parameters() if p.grad is not None]
        if grads and not torch.isfinite(torch.stack(grads).sum()):
            why = f"non-finite gradients with a finite loss ({runtime.OVERFLOW}); {runtime.FINITE}"
            raise runtime.NonFiniteError(f"iteration {i + 1}: {why}")
    run.scaler.step(run.opt)
    run.scaler.update()
    return loss, shown, lr


def with_depth(cfg, depth, acc, *images):
    """images [H, W, 3] side by side, then the depth map of the render (scenes.depth_map, in cfg's scene space)."""
    return torch.cat([*images, scenes.depth_map(depth, acc, cfg.scene_space, cfg.near, cfg.far)], 1)


def evaluate(model, views, cfg, dtype, grid=None, image_dir=None, until=None):
    """PSNR, SSIM and, with ground-truth depth, the mean z-depth error where its alpha > 0.5, of
    renders of views (shared by the processes; with `until`, those done by then: runtime.shared); with
    image_dir, prediction | truth | depth PNGs."""
    device = next(model.parameters()).device

    def score(k):
        t0 = time.perf_counter()
        rgb, depth, acc = render_image(model, view_camera(views.camera, k), views.poses[k].to(device), cfg, dtype, grid)
        seconds, gt, opaque = time.perf_counter() - t0, views.images[k], views.alphas[k] > 0.5
        view = {"view": k * cfg.testskip, "psnr": psnr(rgb, gt), "ssim": ssim(rgb, gt), "seconds": seconds}
        if views.depths is not None and opaque.any():
            view["depth_mae"] = (depth[opaque] - views.depths[k][opaque]).abs().mean().item()
        if image_dir:
            save_image(os.path.join(image_dir, f"r_{k * cfg.testskip:03d}.png"), with_depth(cfg, depth, acc, rgb, gt))
        return view

    per_view = runtime.shared(list(range(len(views.poses))), score, until)
    result = {m: float(np.mean([v[m] for v in per_view])) for m in ("psnr", "ssim")}
    result.update(seconds_per_image=float(np.mean([v["seconds"] for v in per_view])))
    if any("depth_mae" in v for v in per_view):
        result["depth_mae"] = float(np.mean([v["depth_mae"] for v in per_view if "depth_mae" in v]))
    return {**result, "views": per_view}


def result_text(r):
    depth = f" | depth error {r['depth_mae']:.3f}" if "depth_mae" in r else ""
    return f"PSNR {r['psnr']:.2f} dB | SSIM {r['ssim']:.4f}{depth} | {r['seconds_per_image']:.2f} s/image"


def film(model, camera, cfg, dtype, n_frames, grid=None, camera_path="auto"):
    """The video along camera_path, made from the scene's own cameras (data/scenes.py's video_path), seen through
    `camera` (one view's), as uint8 frames: colour | depth map."""
    poses = list(scenes.video_path(cfg, n_frames, camera_path).to(next(model.parameters()).device))

    def frame(c2w):
        rgb, depth, acc = render_image(model, camera, c2w, cfg, dtype, grid)
        return to_uint8(with_depth(cfg, depth, acc, rgb))

    return runtime.shared(poses, frame)


def open_viewer(model, views, cfg, dtype, grid, host, port):
    """The browser's view of model (viewer.py), rendered by render_image, colour or depth as film draws them; views:
    the training views, shown as frustums. viser is optional (requirements-viewer.txt): without it, one line."""
    try:
        import viewer
    except ModuleNotFoundError as e:
        if e.name != "viser":
            raise
        raise runtime.UserError("the viewer needs viser: pip install -r requirements-viewer.txt") from None
    device = next(model.parameters()).device

    def picture(camera, c2w, depth):
        rgb, d, acc = render_image(model, camera, c2w.to(device), cfg, dtype, grid)
        return to_uint8(with_depth(cfg, d, acc) if depth else rgb)

    return viewer.Viewer(views, scenes.video_path(cfg, RENDER_FRAMES), picture, host, port)


# stall_check: a run whose train PSNR has risen less than STALL_DB over its first FIRST_ITERS iterations' learns
# nothing (a dead network, too high a learning rate, a scene space that cuts off what the views see)
FIRST_ITERS, STALL_DB = 20, 3.0


def batch_psnr(losses):
    """The train-batch PSNR of a log line: the mean of its iterations' PSNRs."""
    return float(np.mean([mse_to_psnr(x) for x in losses]))


def log_start(run):
    """The run's first lines: device and precision, sampler, views, folder; the scene's space and bounds."""
    cfg, views, camera = run.cfg, run.train_views, run.train_views.camera
    trained = f"{len(views.poses)} {scenes.train_split(cfg)} views {camera.width}x{camera.height}"
    held = f"{len(run.holdout_views.poses)} {cfg.holdout} views"
    precision = f"{PRECISION_NAMES[run.dtype]} ({run.precision})"
    runtime.log(
        f"mini-NeRF | {run.device.type} {precision} | {cfg.sampler} sampler | {trained} | {held} | run dir {run.dir}"
    )
    runtime.log(f"scene: {run.scene}; near {cfg.near:g}, far {cfg.far:g}, box +-{cfg.bound:.3g}")


def log_progress(run, losses, loss, lr, rays_s, background, first):
    """A log line and metrics record; warnings where training learns nothing: at stall_check, if the train PSNR
    has not risen STALL_DB above `first` (the first FIRST_ITERS iterations', None on a resumed run), at
    collapse_check if it fits only the background."""
    train_psnr = batch_psnr(losses)
    occupied = {"occupied": run.grid.occupied.float().mean().item()} if run.grid is not None else {}
    grid_note = f" | {occupied['occupied']:.1%} of cells occupied" if occupied else ""
    speed = f"{run.train_time:.0f}s | {rays_s:.0f} rays/s"
    runtime.log(
        f"iter {run.it:06d} | loss {loss:.4f} | train-batch psnr {train_psnr:.2f} dB | lr {lr:.2e} | {speed}{grid_note}"
    )
    append_metrics(run, {"loss": loss, "train_psnr": train_psnr, "lr": lr, **occupied})
    at = lambda check: check <= run.it < check + run.cfg.i_print
    if at(run.cfg.stall_check) and first is not None and train_psnr < first + STALL_DB:
        rose = f"train PSNR {train_psnr:.2f} dB at iteration {run.it}, {train_psnr - first:+.2f} dB on the first"
        rose += f" {FIRST_ITERS} iterations' ({first:.2f} dB)"
        runtime.log(f"warning: {rose}: it is learning nothing; try another --lr (now {run.cfg.lr:g}), a new --seed, "
            f"or another --scene_space (now {run.cfg.scene_space})")  # fmt: skip
    if at(run.cfg.collapse_check) and train_psnr < background + 1.0:
        level = f"train PSNR {train_psnr:.2f} dB at iteration {run.it}, the background-only level ({background:.2f} dB)"
        hint = "the scene may have collapsed to empty space; try a longer --precrop_iters or a new --seed"
        runtime.log(f"warning: {level}: {hint}")


def log_holdout(run, result):
    """The EMA weights' score on the held-out views: a log line, and val_psnr ... (or test_) records."""
    split, n, of = run.cfg.holdout, len(result["views"]), len(run.holdout_views.poses)
    views = f"{n} {split} views" if n == of else f"{n} of {of} {split} views, all end_share {run.cfg.end_share} allowed"
    runtime.log(f"iter {run.it:06d} | {split.upper()} {result_text(result)} (EMA weights, {views})")
    scores = {k if k == "seconds_per_image" else f"{split}_{k}": v for k, v in result.items() if k != "views"}
    append_metrics(run, {**scores, f"{split}_views": n})


def log_expected_time(run, steps, seconds):
    """After the first steps on a CPU: how long the run will take, where that is more than an hour."""
    budget = run.cfg.time_budget - run.train_time if run.cfg.time_budget > 0 else math.inf
    left = min((run.cfg.n_iters - run.it) * seconds / steps, budget)
    if left > 3600:
        took = f"{seconds / steps:.2f} s a step on this CPU"
        days = f"{left / 86400:.1f} days" if left > 86400 else f"{left / 3600:.1f} hours"
        runtime.log(f"note: {took}, the rest of the run would take {days}; --preset cpu trains lego in 10 minutes")


def update_grid(grid, density_fn, it, cfg):
    """The grid's update after iteration `it`, if cells_to_measure has cells then: each process measures its share
    of them, and all update by the summed measurements and by what every process's rays saw."""
    ids, block = cells_to_measure(grid, it, cfg)
    if ids is None:
        return
    lattice = grid.coarser(block) if block > 1 else grid  # by blocks: the blocks, as the cells of a coarser grid
    cells = torch.arange(lattice.cells**3, device=ids.device) if block > 1 else ids  # (ids then: every cell, in order)
    sigma = torch.zeros(len(cells), device=ids.device)
    runtime.summed_shares(lambda part: lattice.measure(density_fn, part), cells, sigma)
    if block > 1:  # each cell its block's sigma
        n = lattice.cells
        sigma = sigma.view(n, 1, n, 1, n, 1).expand(n, block, n, block, n, block).flatten()
    runtime.largest(grid.seen)
    grid.update(ids, sigma, cfg.occ_decay, cfg.occ_thresh, cfg.occ_sight)


def timed_step(run, i):
    """Iteration i on the training clock: train_step, the EMA and the grid's schedule."""
    sync(run.device)
    t0 = time.perf_counter()
    loss, shown, lr = train_step(run, i)
    run.ema.update(run.model)
    run.it = i + 1
    if run.grid is not None:
        with autocast(run.device, run.dtype):
            update_grid(run.grid, run.model["fine"].density, run.it, run.cfg)
    sync(run.device)
    run.train_time += time.perf_counter() - t0
    return loss, shown, lr


def train(cfg, resume=None, view=None):
    """Train, log, save, test and film; whatever stops it, what was not saved is saved first. view: (host, port) of a
    browser viewer of the EMA weights, served by the first process between steps."""
    run = Run(cfg, resume)
    cfg = run.cfg  # with what the scene decided
    background = psnr(torch.full_like(run.train_views.images, scenes.background(cfg)), run.train_views.images)
    start, start_time, losses, stop, first = run.it, run.train_time, [], [], []
    viewer = None
    if view and runtime.rank() == 0:  # the first process serves the browser
        viewer = open_viewer(run.ema.shadow, run.train_views, cfg, run.dtype, run.grid, *view)
    quiet = not sys.stderr.isatty() or runtime.rank() > 0  # in a log file, the log lines carry the progress
    bar = tqdm(range(run.it, cfg.n_iters), initial=run.it, total=cfg.n_iters, dynamic_ncols=True, disable=quiet)
    with runtime.stop_signals(stop), bar, viewer or contextlib.nullcontext():
        with runtime.phase(run, "writing the log"):
            log_start(run)
        for i in bar:
            with runtime.phase(run, "a training step", f"--batch_rays (now {cfg.batch_rays})", step=True):
                loss, shown, lr = timed_step(run, i)
                signum, out_of_time = runtime.agree(
                    [stop[0] if stop else 0, 0 < cfg.time_budget <= run.train_time], run.device
                )
            if viewer:
                viewer.between_steps(run.it)
            losses.append(shown.item())
            first += losses[-1:] if start == 0 and run.it <= FIRST_ITERS else []
            last = run.it == cfg.n_iters or out_of_time
            with runtime.phase(run, "writing the log"):
                if run.it == start + 10 and run.device.type == "cpu":
                    log_expected_time(run, 10, run.train_time - start_time)
                if run.it % cfg.i_print == 0 or last:
                    rays_s = (run.it - start) * cfg.batch_rays / max(run.train_time - start_time, 1e-9)
                    bar.set_postfix(loss=f"{loss.item():.4f}", rays_s=f"{rays_s:.0f}")
                    early = batch_psnr(first) if len(first) == FIRST_ITERS else None
                    log_progress(run, losses, loss.item(), lr, rays_s, background, early)
                    losses = []
            if run.it % cfg.i_save == 0 or last or signum:  # the checkpoint first: nothing after it can lose it
                run.save()
            if signum:
                raise runtime.Stopped(signum, f"{signal.Signals(signum).name} at iteration {run.it}{run.hint()}")
            end = last and cfg.end_share * cfg.time_budget > 0  # a budget's end: at most end_share of it more
            until = time.monotonic() + cfg.end_share * cfg.time_budget if end else None
            if run.it % cfg.i_test == 0 or last:
                with runtime.phase(run, f"the {cfg.holdout} evaluation", f"--chunk (now {cfg.chunk})"):
                    result = evaluate(run.ema.shadow, run.holdout_views, cfg, run.dtype, run.grid, until=until)
                with runtime.phase(run, "writing the log"):
                    log_holdout(run, result)
            video, why = cfg.i_video and (run.it % cfg.i_video == 0 or last), "i_video 0"
            if video and end:  # the video's frames take about as long as a held-out view each
                need = math.ceil(VIDEO_FRAMES / runtime.world_size()) * result["seconds_per_image"]
                if runtime.from_first(time.monotonic() + need > until):
                    video, why = False, f"its {VIDEO_FRAMES} frames would take ~{need:.0f} s, past end_share's time"
            if video:
                with runtime.phase(run, "the video", f"--chunk (now {cfg.chunk})"):
                    camera = view_camera(run.holdout_views.camera, 0)
                    frames = film(run.ema.shadow, camera, cfg, run.dtype, VIDEO_FRAMES, run.grid)
                    save_video(os.path.join(run.dir, f"video_{run.it:06d}.mp4"), frames, VIDEO_FPS)
            elif last:
                with runtime.phase(run, "writing the log"):
                    latest = os.path.join(run.dir, "latest.pt")
                    runtime.log(f"no video ({why}): python nerf_single.py render --checkpoint {latest}")
            if out_of_time:
                with runtime.phase(run, "writing the log"):
                    runtime.log(f"time budget of {cfg.time_budget:.0f}s of training reached at iteration {run.it}")
                break
    return run.dir


def run_eval(path, overrides=None):
    """The test views scored, into a new folder beside the checkpoint (eval_<iter>, or eval_<iter>_2, ...:
    an evaluation never overwrites another), with results.json saying the settings it ran with."""
    r = restore(path, overrides)
    views = scenes.load_views(r.cfg, "test", skip=r.cfg.testskip)
    # the first process makes it, and every process writes its views' images there
    image_dir = runtime.new_folder(os.path.dirname(path) or ".", f"eval_{r.iter:06d}") if runtime.rank() == 0 else None
    image_dir = runtime.from_first(image_dir)
    result = evaluate(r.model, views, r.cfg, r.dtype, r.grid, image_dir)
    settings = {k: getattr(r.cfg, k) for k in ("sampler", "res", "testskip", "chunk", "N_coarse", "N_fine", "T_min")}
    result.update(checkpoint=path, iter=r.iter, device=r.device.type, precision=PRECISION_NAMES[r.dtype])
    result.update(settings=settings, overrides=overrides or {})
    if runtime.rank() == 0:
        runtime.write_text(os.path.join(image_dir, "results.json"), json.dumps(result, indent=1))
    runtime.log(f"test {result_text(result)} | {len(views.poses)} views -> {image_dir}")
    return result


def run_render(path, overrides=None, n_frames=RENDER_FRAMES, fps=30, camera_path="auto"):
    if n_frames < 1 or fps < 1:
        raise runtime.UserError(f"--n_frames and --fps must be positive, got {n_frames} and {fps}")
    r = restore(path, overrides)
    # the test cameras' intrinsics and image size at the run's resolution (one view read)
    camera = view_camera(scenes.load_views(r.cfg, "test", skip=sys.maxsize).camera, 0)
    video = os.path.join(os.path.dirname(path) or ".", f"render_{r.iter:06d}.mp4")
    save_video(video, film(r.model, camera, r.cfg, r.dtype, n_frames, r.grid, camera_path), fps)
    runtime.log(f"wrote {video} ({n_frames} frames at {fps} fps)")
    return video


def run_view(path, overrides, host, port):
    """A checkpoint in the browser (open_viewer) until Ctrl-C."""
    r = restore(path, overrides)
    views = scenes.load_views(r.cfg, scenes.train_split(r.cfg))  # the training cameras, shown as frustums
    open_viewer(r.model, views, r.cfg, r.dtype, r.grid, host, port).serve()


# ----------------------------------------------------------------------------- command line
class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2, like every other user error
        raise runtime.UserError(message)


def bool_value(text):
    if text.lower() not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
        raise argparse.ArgumentTypeError(f"expects true or false, got {text!r}")
    return text.lower() in ("1", "true", "yes", "on")


def parse_args(argv):
    """(command, its options, Config overrides); no command is train. Config's comments are the options' help."""
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["train", *argv]
    comments = dict(re.findall(r"^ +(\w+): \w+ = .+?# (.+)$", inspect.getsource(Config), re.M))
    parser = ArgumentParser("nerf_single.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    about = dict(train="train from scratch (also what no command means), or resume",
                 eval="score a checkpoint on the test views",
                 render="a video of a checkpoint along the scene's camera path: colour | depth",
                 view="look around a checkpoint in the browser (viser: requirements-viewer.txt)")  # fmt: skip
    subs = {name: commands.add_parser(name, help=text, description=text) for name, text in about.items()}
    subs["train"].add_argument("--resume", metavar="PATH", help="continue the run of this checkpoint")
    subs["train"].add_argument("--preset", choices=PRESETS, help="a named set of settings, under the ones given")
    subs["train"].add_argument("--view", action="store_true", default=None, help="watch it learn in the browser")
    for name in ("eval", "render", "view"):
        subs[name].add_argument("--checkpoint", metavar="PATH", required=True)
    for name in ("train", "view"):
        where = dict(default=argparse.SUPPRESS, help="the viewer's address [127.0.0.1] (0.0.0.0: every network's)")
        subs[name].add_argument("--host", **where)
        where = dict(default=argparse.SUPPRESS, help="the viewer's port [8080] (taken: the next free one)")
        subs[name].add_argument("--port", type=int, **where)
    subs["render"].add_argument("--n_frames", type=int, default=RENDER_FRAMES)
    subs["render"].add_argument("--fps", type=int, default=30)
    subs["render"].add_argument(
        "--path", dest="camera_path", choices=("auto", *scenes.PATHS), default="auto", help="the camera path"
    )
    for sub in subs.values():
        group = sub.add_argument_group("settings: the fields of Config (on top of a checkpoint's own)")
        for f in fields(Config):
            kind, help = bool_value if f.type is bool else f.type, f"{comments[f.name]} [{f.default!r}]"
            metavar = f.type.__name__.upper()
            group.add_argument(f"--{f.name}", type=kind, default=argparse.SUPPRESS, metavar=metavar, help=help)
    args, names = vars(parser.parse_args(argv)), {f.name for f in fields(Config)}
    opts = {k: v for k, v in args.items() if k not in names and k != "command" and v is not None}
    return args["command"], opts, {k: v for k, v in args.items() if k in names}


def main(argv=None):
    """Run a command; the exit code says how it ended (runtime.command: under torchrun, in the process group)."""

    def body():
        command, opts, overrides = parse_args(sys.argv[1:] if argv is None else list(argv))
        view = command == "view" or opts.get("view")  # view, or train --view
        if {"host", "port"} & opts.keys() and not view:
            raise runtime.UserError("--host and --port are the viewer's: add --view")
        view = (opts.get("host", "127.0.0.1"), opts.get("port", 8080)) if view else None
        if command == "eval":
            run_eval(opts["checkpoint"], overrides)
        elif command == "render":
            run_render(opts["checkpoint"], overrides, opts["n_frames"], opts["fps"], opts["camera_path"])
        elif command == "view":
            run_view(opts["checkpoint"], overrides, *view)
        elif "resume" in opts:  # a resumed run keeps its own config, plus any overrides
            if "preset" in opts:
                raise runtime.UserError("--preset is for a new run: a resumed run keeps the settings of its checkpoint")
            train(load_checkpoint(opts["resume"], overrides)[1], opts["resume"], view)
        else:
            train(preset_config(opts.get("preset"), overrides), view=view)

    return runtime.command(body, user_errors=(DataError,))  # DataError: a scene that cannot be read, the user's


if __name__ == "__main__":
    sys.exit(main())
