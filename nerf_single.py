"""mini-NeRF: a single-file, faithful NeRF (Mildenhall et al., 2020) in PyTorch.

    python nerf_single.py                              # train lego with the paper's settings
    python nerf_single.py train --res 100 --W 128      # any Config field: --name value
    python nerf_single.py train --resume checkpoints/lego/latest.pt
    python nerf_single.py eval   --checkpoint checkpoints/lego/latest.pt
    python nerf_single.py render --checkpoint checkpoints/lego/latest.pt --n_frames 120
    python nerf_single.py download lego                # fetch the scene into data/nerf_synthetic
    python nerf_single.py train --scene_dir builtin --res 100   # a built-in scene: no download

Read top to bottom: Config, device and precision, data, rays, the built-in scene,
positional encoding, the MLP, volume rendering, hierarchical sampling, the occupancy grid,
render_rays, EMA and the LR schedule, metrics, files, train / eval / render, the download,
and the command line.
"""
import http.client
import json
import math
import os
import posixpath
import shutil
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from copy import deepcopy
from dataclasses import asdict, dataclass, fields

import imageio.v2 as imageio
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm


# ----------------------------------------------------------------------------- Config
@dataclass
class Config:
    # data: a scene in the NeRF Blender format
    scene_dir: str = "data/nerf_synthetic/lego"   # or "builtin": a procedural scene, no download
    data_url: str = "http://cseweb.ucsd.edu/~viscomp/projects/LF/papers/ECCV20/nerf/nerf_example_data.zip"
    res: int = 400                # image width in pixels for training and evaluation
    white_bkgd: bool = True       # Blender scenes are rendered on transparency
    testskip: int = 8             # evaluate on every testskip-th test view
    near: float = 2.0
    far: float = 6.0
    # model (paper, Appendix A)
    L_pos: int = 10               # frequencies of gamma(x): 3 + 6*10 = 63 inputs
    L_dir: int = 4                # frequencies of gamma(d): 3 + 6*4 = 27 inputs
    D: int = 8                    # layers of the position trunk
    W: int = 256                  # their width
    skip: int = 4                 # gamma(x) is concatenated again after this layer
    N_coarse: int = 64            # stratified samples per ray
    N_fine: int = 128             # extra importance samples per ray
    # sampler: "occupancy" evaluates the MLP only where the scene is (the benchmark's choice);
    # "uniform" is the paper's
    sampler: str = "occupancy"
    bound: float = 1.5            # occupancy: the scene lies in [-bound, bound]^3
    occ_res: int = 128            # occupancy grid cells per side
    occ_thresh: float = 0.05      # a cell is empty when alpha across it stays below this
    occ_warmup: int = 256         # iterations before the grid's first measurement
    occ_every: int = 16           # iterations between grid updates
    occ_decay: float = 0.95       # running-max decay of a cell's density per update
    T_min: float = 1e-4           # occupancy, rendering: stop a ray once T_i falls below this
    # optimisation
    batch_rays: int = 4096
    lr: float = 5e-4
    warmup_iters: int = 1000
    lr_decay: int = 250           # the LR falls 10x every lr_decay thousand iterations
    n_iters: int = 200_000
    time_budget: float = 0.0      # also stop after this many seconds of training (0: none)
    ema_decay: float = 0.9999     # EMA weights are the ones evaluated and rendered
    precrop_iters: int = 500      # first iterations sample only the image centre ...
    precrop_frac: float = 0.5     # ... this fraction of it, so white scenes do not collapse
    collapse_check: int = 2000    # warn if train PSNR is still at background level here
    # device and precision
    device: str = "auto"          # auto (cuda, then mps, then cpu) | cuda | mps | cpu
    precision: str = "auto"       # auto (fp16 on cuda, else bf16) | fp32 | bf16 | fp16
    seed: int = 0
    chunk: int = 8192             # rays per forward pass when rendering whole images
    # run: files go to out_dir/run_name (run_name defaults to the scene's folder name)
    out_dir: str = "checkpoints"
    run_name: str = ""
    i_print: int = 100
    i_test: int = 10_000
    i_video: int = 100_000
    i_save: int = 10_000


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2, no traceback."""


def check_config(cfg):
    checks = [
        (cfg.near > 0 and cfg.far > cfg.near, f"need 0 < near < far, got near={cfg.near} far={cfg.far}"),
        (cfg.N_coarse >= 3, f"N_coarse must be at least 3 (the fine samples go between inner coarse ones), got {cfg.N_coarse}"),
        (cfg.N_fine >= 1, f"N_fine must be at least 1, got {cfg.N_fine}"),
        (cfg.res >= 1, f"res must be positive, got {cfg.res}"),
        (cfg.batch_rays >= 1, f"batch_rays must be positive, got {cfg.batch_rays}"),
        (cfg.chunk >= 1, f"chunk must be positive, got {cfg.chunk}"),
        (cfg.testskip >= 1, f"testskip must be at least 1, got {cfg.testskip}"),
        (cfg.D >= 2 and cfg.W >= 2, f"need D >= 2 and W >= 2, got D={cfg.D} W={cfg.W}"),
        (0 <= cfg.skip < cfg.D - 1, f"skip must be a layer index below D-1={cfg.D - 1} (a layer must follow it), got {cfg.skip}"),
        (cfg.L_pos >= 0 and cfg.L_dir >= 0, "L_pos and L_dir must be non-negative"),
        (0.0 <= cfg.ema_decay < 1.0, f"ema_decay must be in [0, 1), got {cfg.ema_decay}"),
        (0.0 < cfg.precrop_frac <= 1.0, f"precrop_frac must be in (0, 1], got {cfg.precrop_frac}"),
        (cfg.lr > 0 and cfg.lr_decay > 0, "lr and lr_decay must be positive"),
        (cfg.n_iters >= 1 and cfg.warmup_iters >= 0 and cfg.occ_warmup >= 0,
         "need n_iters >= 1, warmup_iters >= 0 and occ_warmup >= 0"),
        (min(cfg.i_print, cfg.i_test, cfg.i_video, cfg.i_save) >= 1, "i_print, i_test, i_video, i_save must be positive"),
        (cfg.device in ("auto", "cuda", "mps", "cpu"), f"device must be auto, cuda, mps or cpu, got {cfg.device!r}"),
        (cfg.precision in ("auto", "fp32", "bf16", "fp16"), f"precision must be auto, fp32, bf16 or fp16, got {cfg.precision!r}"),
        (cfg.sampler in ("uniform", "occupancy"), f"sampler must be uniform or occupancy, got {cfg.sampler!r}"),
        (cfg.bound > 0 and cfg.occ_res >= 1 and cfg.occ_every >= 1, "bound, occ_res and occ_every must be positive"),
        (0.0 <= cfg.occ_decay <= 1.0 and cfg.occ_thresh >= 0 and 0.0 <= cfg.T_min < 1.0,
         "need occ_decay in [0, 1], occ_thresh >= 0 and T_min in [0, 1)"),
    ]
    for ok, msg in checks:
        if not ok:
            raise UserError(msg)


# ----------------------------------------------------------------------------- device and precision
def pick_device(name):
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if (name == "cuda" and not torch.cuda.is_available()) or (name == "mps" and not torch.backends.mps.is_available()):
        raise UserError(f"device {name!r} was asked for but is not available here")
    return torch.device(name)


def pick_precision(name, device):
    """The autocast dtype, or None for fp32. The MLP's matrix products run in it; the
    encoding, volume rendering, sampling and the loss always stay in fp32."""
    if name == "auto":
        name = "fp16" if device.type == "cuda" else "bf16"
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]


def precision_name(dtype):
    return {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[dtype]


def autocast(device, dtype):
    return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)


# ----------------------------------------------------------------------------- data
DATA_DIR = "data"   # downloaded scenes and the built-in one, relative to where the program runs


@dataclass
class Views:
    """One split of a scene: images composited on the background, cameras, intrinsics."""
    images: torch.Tensor   # [N, H, W, 3] float in [0, 1]
    alphas: torch.Tensor   # [N, H, W]
    poses: torch.Tensor    # [N, 4, 4] camera-to-world, OpenGL convention (camera looks down -z)
    focal: tuple           # (fx, fy) in pixels
    center: tuple          # (cx, cy) principal point in pixels
    depths: torch.Tensor = None   # [N, H, W] ground-truth z-depth (0 where alpha is 0), if the scene has it

    @property
    def H(self):
        return self.images.shape[1]

    @property
    def W(self):
        return self.images.shape[2]


def read_rgba(fname):
    """An image file as float RGBA [H, W, 4] in [0, 1]. Grey and RGB images are opaque;
    integer pixels are scaled by their type's maximum (16-bit PNGs keep their precision)."""
    try:
        img = np.asarray(imageio.imread(fname))
    except Exception as e:
        raise UserError(f"{fname} cannot be read as an image ({type(e).__name__}): is it truncated or not an image?")
    if img.dtype not in (np.bool_, np.uint8, np.uint16):
        raise UserError(f"{fname} has {img.dtype} pixels: only 8- and 16-bit integer images can be read")
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4):
        raise UserError(f"{fname} has shape {img.shape}: expected grey, grey+alpha, RGB or RGBA pixels")
    x = img.astype(np.float32) / (1.0 if img.dtype == np.bool_ else np.iinfo(img.dtype).max)
    rgb = x[..., :3] if x.shape[-1] >= 3 else np.repeat(x[..., :1], 3, -1)
    alpha = x[..., -1:] if x.shape[-1] in (2, 4) else np.ones_like(x[..., :1])
    return np.concatenate([rgb, alpha], -1)


def read_transforms(path):
    """transforms_<split>.json as a dict with a non-empty list of frames."""
    if not os.path.isfile(path):
        raise UserError(f"{path} not found: a Blender scene needs transforms_{{train,val,test}}.json")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is not valid JSON ({str(e).splitlines()[0]})")
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise UserError(f"{path} has no \"frames\" list: not a Blender-format transforms file")
    return meta


def frame_file(scene_dir, path, k, frame, key="file_path", ext=".png"):
    """The file a frame names, which must lie inside the scene directory (textually: a
    scene may hold symlinks, but no `..` may lead out of it)."""
    if not isinstance(frame, dict) or not isinstance(frame.get(key), str):
        raise UserError(f"{path}: frame {k} has no {key}")
    root = os.path.abspath(scene_dir)
    fname = os.path.abspath(os.path.join(root, frame[key]))
    if os.path.commonpath([root, fname]) != root:
        raise UserError(f"{path}: frame {k}'s {key} {frame[key]!r} points outside the scene directory")
    if not os.path.splitext(fname)[1]:
        fname += ext
    if not os.path.isfile(fname):
        raise UserError(f"{fname} not found (frame {k} of {path})")
    return fname


def intrinsics(meta, path, W0, H0):
    """(fx, fy), (cx, cy) in pixels of the W0 x H0 images: instant-ngp's fl_x, fl_y, cx, cy
    (with w, h) where present, else the Blender scenes' camera_angle_x, square pixels and
    the principal point at the centre."""
    try:
        w, h = float(meta.get("w", W0)), float(meta.get("h", H0))
        if "fl_x" in meta:
            fx = float(meta["fl_x"])
            fy = float(meta.get("fl_y", fx))
        elif "camera_angle_x" in meta:
            fx = fy = 0.5 * W0 / math.tan(0.5 * float(meta["camera_angle_x"]))
        else:
            raise UserError(f"{path} has neither camera_angle_x nor fl_x: the focal length is unknown")
        cx, cy = float(meta.get("cx", W0 / 2)), float(meta.get("cy", H0 / 2))
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: the camera intrinsics are not numbers ({e})")
    if (w, h) != (W0, H0):
        raise UserError(f"{path} says the images are {w:g}x{h:g} (w x h) but they are {W0}x{H0}")
    if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy)):
        raise UserError(f"{path}: the focal length must be positive, got fx={fx} fy={fy}")
    return (fx, fy), (cx, cy)


def load_blender(scene_dir, split, res, white_bkgd=True, skip=1):
    """Read transforms_<split>.json and its RGBA PNGs, composite straight alpha on the
    background (rgb*a + bg*(1-a)) and area-downsample to width `res`. Compositing before
    downsampling is the premultiplied-correct order; a scene already at width `res` is
    left untouched, so a 400x400 copy is not halved again. scene_dir "builtin" is the
    built-in scene at width `res`, written on first use. Ground-truth depth is read where
    every frame names a depth_file_path (.npy, z-depth)."""
    scene_dir = builtin_scene(res) if scene_dir == "builtin" else scene_dir
    if not os.path.isdir(scene_dir):
        raise UserError(f"scene directory {scene_dir!r} not found: download the NeRF synthetic scenes "
                        f"(python nerf_single.py download lego) or put lego there by hand "
                        f"(data/README.md explains the layout), or try --scene_dir builtin")
    path = os.path.join(scene_dir, f"transforms_{split}.json")
    if not os.listdir(scene_dir):
        raise UserError(f"scene directory {scene_dir!r} is empty: {path} not found")
    meta = read_transforms(path)
    frames = meta["frames"][::skip]
    rgba, poses, depths = [], [], []
    with_depth = all(isinstance(fr, dict) and "depth_file_path" in fr for fr in frames)
    for k, frame in enumerate(frames):
        fname = frame_file(scene_dir, path, k * skip, frame)
        img = read_rgba(fname)
        if rgba and img.shape != rgba[0].shape:
            raise UserError(f"{fname} is {img.shape[1]}x{img.shape[0]} but the split's first image is "
                            f"{rgba[0].shape[1]}x{rgba[0].shape[0]}: all images of a split must be one size")
        pose = np.asarray(frame.get("transform_matrix"), dtype=object)
        if pose.shape != (4, 4):
            raise UserError(f"{path}: frame {k * skip} has no 4x4 transform_matrix")
        try:
            poses.append(pose.astype(np.float32))
        except (TypeError, ValueError):
            raise UserError(f"{path}: frame {k * skip}'s transform_matrix is not numbers")
        rgba.append(img)
        if with_depth:
            dname = frame_file(scene_dir, path, k * skip, frame, "depth_file_path", ".npy")
            try:
                depth = np.load(dname, allow_pickle=False)
            except Exception as e:
                raise UserError(f"{dname} cannot be read as a depth map ({type(e).__name__})")
            if depth.shape != img.shape[:2]:
                raise UserError(f"{dname} is {depth.shape} but its image {fname} is {img.shape[:2]}")
            depths.append(depth.astype(np.float32))
    rgba = torch.from_numpy(np.stack(rgba))                         # [N, H0, W0, 4]
    alpha = rgba[..., 3:]
    bg = 1.0 if white_bkgd else 0.0
    rgb = rgba[..., :3] * alpha + bg * (1.0 - alpha)
    H0, W0 = rgba.shape[1:3]
    (fx, fy), (cx, cy) = intrinsics(meta, path, W0, H0)
    if res > W0:
        raise UserError(f"res={res} is larger than the images' width {W0}: no upsampling")
    H = round(H0 * res / W0)
    depth = torch.from_numpy(np.stack(depths))[..., None] if with_depth else None
    if res != W0:
        # depth is averaged where the surface covers the pixel, as volume rendering weighs it
        x = torch.cat([rgb, alpha] + ([depth * alpha] if with_depth else []), -1).permute(0, 3, 1, 2)
        x = F.interpolate(x, size=(H, res), mode="area").permute(0, 2, 3, 1)
        rgb, alpha = x[..., :3], x[..., 3:4]
        if with_depth:
            depth = x[..., 4:] / alpha.clamp(min=1e-6) * (alpha > 0)
    sx, sy = res / W0, H / H0   # the angle holds at any size: intrinsics scale with the image
    return Views(rgb.contiguous(), alpha[..., 0].contiguous(), torch.from_numpy(np.stack(poses)),
                 (fx * sx, fy * sy), (cx * sx, cy * sy), depth[..., 0].contiguous() if with_depth else None)


# ----------------------------------------------------------------------------- rays
def pixel_rays(i, j, focal, center, c2w):
    """Rays through the centres of pixels (column i, row j). Camera space is OpenGL's:
    x right, y up, looking down -z; `c2w` [..., 4, 4] rotates and places them in the world."""
    fx, fy = focal
    cx, cy = center
    dirs = torch.stack([(i + 0.5 - cx) / fx, -(j + 0.5 - cy) / fy, -torch.ones_like(i)], -1)
    rays_d = (c2w[..., :3, :3] @ dirs[..., None])[..., 0]
    rays_o = c2w[..., :3, 3].expand_as(rays_d)
    return rays_o, rays_d


def get_rays(H, W, focal, c2w, center=None):
    """All H*W rays of one camera, [H, W, 3] each. `focal` is f or (fx, fy); the principal
    point defaults to the image centre."""
    focal = (focal, focal) if isinstance(focal, (int, float)) else focal
    j, i = torch.meshgrid(torch.arange(H, dtype=torch.float32, device=c2w.device),
                          torch.arange(W, dtype=torch.float32, device=c2w.device), indexing="ij")
    return pixel_rays(i, j, focal, center or (W / 2, H / 2), c2w)


def pose_spherical(theta, phi, radius):
    """Camera-to-world of a camera on a sphere of `radius` looking at the origin, at
    azimuth `theta` and elevation `phi` (degrees), in the Blender scenes' world frame (z up)."""
    th, ph = math.radians(theta), math.radians(phi)
    trans = torch.tensor([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, radius], [0, 0, 0, 1]], dtype=torch.float32)
    rot_phi = torch.tensor([[1, 0, 0, 0], [0, math.cos(ph), -math.sin(ph), 0],
                            [0, math.sin(ph), math.cos(ph), 0], [0, 0, 0, 1]], dtype=torch.float32)
    rot_theta = torch.tensor([[math.cos(th), 0, -math.sin(th), 0], [0, 1, 0, 0],
                              [math.sin(th), 0, math.cos(th), 0], [0, 0, 0, 1]], dtype=torch.float32)
    blender = torch.tensor([[-1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=torch.float32)
    return blender @ rot_theta @ rot_phi @ trans


def slab(rays_o, rays_d, lo, hi):
    """The slab method for the axis-aligned box [lo, hi]: per axis, the t at which rays
    o + t d enter and leave that axis's slab ([R, 3] each). A zero direction component
    either spans its slab (-inf, inf) or misses it whole (inf, -inf), rather than
    dividing 0 by 0."""
    zero = rays_d == 0
    d = torch.where(zero, torch.ones_like(rays_d), rays_d)
    t1, t2 = (lo - rays_o) / d, (hi - rays_o) / d
    inf = torch.full_like(rays_d, float("inf"))
    inside = (rays_o >= lo) & (rays_o <= hi)
    t_lo = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    return t_lo, t_hi


# ----------------------------------------------------------------------------- the built-in scene
# A small scene in the Blender format, ray-cast against analytic shapes, so the program runs
# (and is tested) with no download and with exact ground truth: alpha is whether a pixel's
# centre ray hits a shape, depth is the hit's z-depth t along get_rays' d (whose camera-space
# z is -1), the quantity render_rays' depth estimates. All shapes lie within radius 1.9 of
# the origin, so with cameras at radius 4 every hit is inside the default near=2, far=6.
BUILTIN_SPHERES = [   # centre, radius, look
    ((-0.45, -0.3, -0.15), 0.5, "checker"),
    ((0.5, 0.4, -0.25), 0.4, "glossy"),     # a highlight that moves with the view direction
]
BUILTIN_BOXES = [     # min corner, max corner, look
    ((-1.0, -1.0, -0.95), (1.0, 1.0, -0.65), "tiles"),
    ((0.15, -0.85, -0.65), (0.75, -0.25, 0.05), "stripes"),
    ((-0.04, 0.55, -0.65), (0.04, 0.63, 0.95), "pole"),      # thin: ~3 pixels wide at 100x100
]
BUILTIN_LIGHT = (0.4, -0.3, 0.85)
BUILTIN_SPLITS = {"train": 100, "val": 10, "test": 40}


def hit_sphere(o, d, c, r):
    """Smallest t > 0 with |o + t d - c| = r (inf where the ray misses), and the normal."""
    oc = o - torch.tensor(c, dtype=o.dtype)
    a, b, q = (d * d).sum(-1), 2 * (d * oc).sum(-1), (oc * oc).sum(-1) - r * r
    disc = b * b - 4 * a * q
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    t = torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, math.inf))
    return t, (o + t[:, None] * d - torch.tensor(c, dtype=o.dtype)) / r


def hit_box(o, d, lo, hi):
    """Entry t of the axis-aligned box (inf where the ray misses), and the normal of the
    face it enters through."""
    t_lo, t_hi = slab(o, d, torch.tensor(lo, dtype=o.dtype), torch.tensor(hi, dtype=o.dtype))
    t_in, axis = t_lo.max(-1)
    t_out = t_hi.min(-1).values
    t = torch.where((t_in <= t_out) & (t_in > 0), t_in, torch.full_like(t_in, math.inf))
    n = -F.one_hot(axis, 3).to(o.dtype) * torch.sign(d)
    return t, n


def shade_builtin(look, p, n, d):
    """Colour of surface points p with normals n seen along d: a texture times diffuse light,
    plus a view-dependent Blinn-Phong highlight on the glossy sphere."""
    light = torch.tensor(BUILTIN_LIGHT, dtype=p.dtype)
    light = light / light.norm()
    diffuse = 0.35 + 0.65 * (n @ light).clamp(min=0)[:, None]

    def two(mask, a, b):
        return torch.where(mask[:, None], torch.tensor(a, dtype=p.dtype), torch.tensor(b, dtype=p.dtype))
    if look == "checker":   # 8 x 4 squares in longitude and latitude
        lon, lat = torch.atan2(n[:, 1], n[:, 0]), torch.asin(n[:, 2].clamp(-1, 1))
        odd = (torch.floor(lon / (math.pi / 4)) + torch.floor(lat / (math.pi / 4))) % 2 == 1
        base = two(odd, (0.95, 0.55, 0.1), (0.35, 0.12, 0.05))
    elif look == "tiles":
        base = two((torch.floor(p[:, 0] / 0.25) + torch.floor(p[:, 1] / 0.25)) % 2 == 1,
                   (0.8, 0.78, 0.7), (0.3, 0.55, 0.35))
    elif look == "stripes":
        base = two(torch.sin(2 * math.pi * p[:, 2] / 0.2) > 0, (0.85, 0.15, 0.15), (0.95, 0.85, 0.3))
    elif look == "pole":
        base = torch.tensor((0.12, 0.12, 0.15), dtype=p.dtype).expand_as(p)
    else:                   # glossy
        base = torch.tensor((0.15, 0.3, 0.85), dtype=p.dtype).expand_as(p)
    rgb = base * diffuse
    if look == "glossy":
        h = light - d / d.norm(dim=-1, keepdim=True)
        h = h / h.norm(dim=-1, keepdim=True)
        rgb = rgb + 0.9 * ((n * h).sum(-1).clamp(min=0) ** 40)[:, None]
    return rgb.clamp(0, 1)


def cast_rays(rays_o, rays_d):
    """Nearest hit among the built-in shapes: (t [R], rgb [R, 3], hit [R])."""
    o, d = rays_o.double(), rays_d.double()
    shapes = ([(hit_sphere(o, d, c, r), look) for c, r, look in BUILTIN_SPHERES] +
              [(hit_box(o, d, lo, hi), look) for lo, hi, look in BUILTIN_BOXES])
    ts = torch.stack([t for (t, _), _ in shapes])                   # [S, R]
    t, nearest = ts.min(0)
    hit = torch.isfinite(t)
    rgb = torch.zeros_like(o)
    for s, ((t_s, n_s), look) in enumerate(shapes):
        m = hit & (nearest == s)
        rgb[m] = shade_builtin(look, o[m] + t[m, None] * d[m], n_s[m], d[m])
    return torch.where(hit, t, torch.zeros_like(t)), rgb, hit


def write_builtin_scene(root, W=100, H=None, center=None, seed=0, splits=None, camera_angle_x=0.6911):
    """Write the built-in scene to root: per split, transforms_<split>.json (camera_angle_x
    like lego, and instant-ngp's fl_x, fl_y, cx, cy, w, h, which also say where an
    off-centre principal point lies) and per view an RGBA PNG plus its exact z-depth as
    .npy (0 where alpha is 0).
    Cameras lie on the upper hemisphere at radius 4, looking at the origin, drawn from `seed`."""
    H = H or W
    cx, cy = center or (W / 2, H / 2)
    f = 0.5 * W / math.tan(0.5 * camera_angle_x)
    rng = np.random.default_rng(seed)
    for split, n in (splits or BUILTIN_SPLITS).items():
        os.makedirs(os.path.join(root, split), exist_ok=True)
        frames = []
        for k in range(n):
            theta = rng.uniform(-180.0, 180.0)
            phi = -math.degrees(math.asin(rng.uniform(0.1, 0.95)))   # even in area over the hemisphere
            c2w = pose_spherical(theta, phi, 4.0)
            rays_o, rays_d = get_rays(H, W, (f, f), c2w, (cx, cy))
            t, rgb, hit = cast_rays(rays_o.reshape(-1, 3), rays_d.reshape(-1, 3))
            rgba = torch.cat([rgb, hit[:, None].double()], -1).reshape(H, W, 4)
            name = f"{split}/r_{k}"
            imageio.imwrite(os.path.join(root, name + ".png"), (rgba.numpy() * 255 + 0.5).astype(np.uint8))
            np.save(os.path.join(root, name + "_depth.npy"), t.reshape(H, W).float().numpy())
            frames.append({"file_path": "./" + name, "depth_file_path": f"./{name}_depth.npy",
                           "transform_matrix": c2w.tolist()})
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as fh:
            json.dump({"camera_angle_x": camera_angle_x, "fl_x": f, "fl_y": f, "cx": cx, "cy": cy,
                       "w": W, "h": H, "frames": frames}, fh, indent=1)
    return root


def builtin_scene(res):
    """The built-in scene at width res, under DATA_DIR; written on first use to a temporary
    folder that is renamed into place, so a crash never leaves a scene that looks complete."""
    root = os.path.join(DATA_DIR, f"builtin_{res}")
    if not os.path.isdir(root):
        tmp = f"{root}.tmp{os.getpid()}"
        print(f"writing the built-in scene to {root} (first use)")
        try:
            write_builtin_scene(tmp, res)
            os.rename(tmp, root)
        except OSError:
            if not os.path.isdir(root):
                raise
        finally:          # also when interrupted; or another process renamed its copy first
            shutil.rmtree(tmp, ignore_errors=True)
    return root


# ----------------------------------------------------------------------------- positional encoding
def positional_encoding(x, L):
    """gamma(x) = (x, sin(2^0 x), cos(2^0 x), ..., sin(2^{L-1} x), cos(2^{L-1} x)), [..., 3 + 6L].

    The frequencies are 2^k without the paper's pi, as in the original code: scene points
    reach |x| ~ 4, so the lowest frequency still spans the scene without wrapping. Always
    computed in fp32: at L=10, 2^9 x needs more mantissa than bf16 or fp16 has."""
    with torch.autocast(x.device.type, enabled=False):
        x = x.float()
        freqs = 2.0 ** torch.arange(L, dtype=torch.float32, device=x.device)
        xf = x[..., None, :] * freqs[:, None]                       # [..., L, 3]
        enc = torch.stack([torch.sin(xf), torch.cos(xf)], -2)       # [..., L, 2, 3]
        return torch.cat([x, enc.flatten(-3)], -1)


# ----------------------------------------------------------------------------- the NeRF MLP
class NeRF(nn.Module):
    """F(x, d) -> (c, sigma). sigma depends on position only; colour also on direction."""

    def __init__(self, cfg):
        super().__init__()
        self.L_pos, self.L_dir, self.skip = cfg.L_pos, cfg.L_dir, cfg.skip
        pos_ch, dir_ch = 3 + 6 * cfg.L_pos, 3 + 6 * cfg.L_dir
        self.pts_layers = nn.ModuleList(
            nn.Linear(pos_ch if i == 0 else cfg.W + (pos_ch if i == cfg.skip + 1 else 0), cfg.W)
            for i in range(cfg.D))
        self.sigma_layer = nn.Linear(cfg.W, 1)
        self.feature_layer = nn.Linear(cfg.W, cfg.W)
        self.dir_layer = nn.Linear(cfg.W + dir_ch, cfg.W // 2)
        self.rgb_layer = nn.Linear(cfg.W // 2, 3)

    def trunk(self, x):
        g = positional_encoding(x, self.L_pos)
        h = g
        for i, layer in enumerate(self.pts_layers):
            h = F.relu(layer(h))
            if i == self.skip:
                h = torch.cat([h, g.to(h.dtype)], -1)
        return h

    def density(self, x):
        """sigma before ReLU at points x [..., 3], without the colour branch."""
        return self.sigma_layer(self.trunk(x))[..., 0]

    def forward(self, x, d):
        """x: [..., 3] points; d: unit view directions broadcastable to x (one per ray is
        enough: it is encoded once and shared by the ray's samples). Returns raw [..., 4] =
        (rgb logits, sigma before ReLU)."""
        h = self.trunk(x)
        sigma = self.sigma_layer(h)
        feature = self.feature_layer(h)
        gd = positional_encoding(d, self.L_dir).to(feature.dtype).expand(*feature.shape[:-1], -1)
        h = F.relu(self.dir_layer(torch.cat([feature, gd], -1)))
        return torch.cat([self.rgb_layer(h), sigma], -1)


def make_model(cfg):
    return nn.ModuleDict({"coarse": NeRF(cfg), "fine": NeRF(cfg)})


# ----------------------------------------------------------------------------- volume rendering
DELTA_INF = 1e10   # the last sample's interval reaches to infinity (it stays in fp32: > fp16's max)
SIGMA_MAX = 1e10   # sigma beyond this is opaque anyway; the cap keeps sigma*delta from inf*0 = NaN


def intervals(z_vals, rays_d, end=None):
    """delta_i = (t_{i+1} - t_i) |d| in world units. The last interval reaches `end` [R, 1]
    if given, else to infinity whatever |d| is (the sentinel is appended after the scaling)."""
    rays_d = rays_d.to(torch.promote_types(rays_d.dtype, z_vals.dtype))
    norm = rays_d.norm(dim=-1, keepdim=True)
    delta = (z_vals[..., 1:] - z_vals[..., :-1]).clamp(min=0.0) * norm
    last = (torch.full_like(delta[..., :1], DELTA_INF) if end is None
            else (end - z_vals[..., -1:]).clamp(min=0.0) * norm)
    return torch.cat([delta, last], -1)


def volume_render(raw, z_vals, rays_d, white_bkgd=False, delta=None):
    """The quadrature of the paper's Eq. 3 on samples z_vals [R, N] of rays r(t) = o + t d.

        delta_i = (t_{i+1} - t_i) |d|            world-space interval (the last one: infinite)
        alpha_i = 1 - exp(-sigma_i delta_i)
        T_i     = exp(-sum_{j<i} sigma_j delta_j) = prod_{j<i} (1 - alpha_j)
        weights = T_i alpha_i,  C = sum_i weights_i c_i  (+ (1 - sum_i weights_i) * white)

    T_i is an exclusive cumulative sum in log space: exact, with no cumprod underflow and no
    1e-10 fudge. Runs in fp32 whatever the autocast (float64 inputs stay float64). `delta`
    [R, N] replaces intervals(z_vals, rays_d) where samples are not contiguous (the occupancy
    sampler skips empty space). Returns (rgb_map [R, 3], depth [R]: the weighted mean of z,
    weights [R, N])."""
    with torch.autocast(raw.device.type, enabled=False):
        raw, z_vals = (x.to(torch.promote_types(x.dtype, torch.float32)) for x in (raw, z_vals))
        delta = intervals(z_vals, rays_d) if delta is None else delta.to(z_vals.dtype)
        sigma_delta = F.relu(raw[..., 3]).clamp(max=SIGMA_MAX) * delta
        alpha = -torch.expm1(-sigma_delta)
        T = torch.exp(-torch.cat([torch.zeros_like(sigma_delta[..., :1]),
                                  torch.cumsum(sigma_delta[..., :-1], -1)], -1))
        weights = T * alpha
        rgb = torch.sigmoid(raw[..., :3])
        rgb_map = (weights[..., None] * rgb).sum(-2)
        acc = weights.sum(-1)
        depth = (weights * z_vals).sum(-1) / acc.clamp(min=1e-10)
        if white_bkgd:
            rgb_map = rgb_map + (1.0 - acc[..., None])
        return rgb_map, depth, weights


# ----------------------------------------------------------------------------- hierarchical sampling
def sample_pdf(bins, weights, N, det=False, u=None):
    """Draw N samples per ray from the piecewise-constant PDF that `weights` [R, B] put on
    the intervals between `bins` [R, B+1] (paper section 5.2), by inverting its piecewise-
    linear CDF. det=True uses evenly spaced u in [0, 1]; `u` [R, N] may be given directly."""
    if not torch.isfinite(weights).all():
        raise ValueError("sample_pdf: weights contain NaN or inf (the network's density is not finite)")
    weights = weights.float() + 1e-5          # the paper's floor: empty bins still get samples
    cdf = torch.cumsum(weights, -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf / cdf[..., -1:]], -1)  # ends at exactly 1
    if u is None:
        shape = (*cdf.shape[:-1], N)
        u = (torch.linspace(0.0, 1.0, N, device=cdf.device).expand(shape) if det
             else torch.rand(shape, device=cdf.device))
    return interp(u, cdf, bins)


def interp(x, xp, fp):
    """Piecewise-linear interpolation through the points (xp, fp) at x, row by row, like
    np.interp: xp [R, K] non-decreasing, fp [R, K], x [R, N]. Beyond the ends it holds the
    end values; on a flat stretch of xp it takes the stretch's far end."""
    K = xp.shape[-1]
    idx = torch.searchsorted(xp.contiguous(), x.contiguous(), right=True)
    below, above = (idx - 1).clamp(0, K - 1), idx.clamp(max=K - 1)
    x_b, x_a = xp.gather(-1, below), xp.gather(-1, above)
    f_b, f_a = fp.gather(-1, below), fp.gather(-1, above)
    denom = x_a - x_b
    t = ((x - x_b) / torch.where(denom > 0, denom, torch.ones_like(denom))).clamp(0.0, 1.0)
    return f_b + t * (f_a - f_b)


# ----------------------------------------------------------------------------- occupancy: model only what the scene needs
def ray_box(rays_o, rays_d, bound):
    """Entry and exit t of rays o + t d through the box [-bound, bound]^3; t_in >= t_out
    where a ray misses it."""
    t_lo, t_hi = slab(rays_o, rays_d, -bound, bound)
    return t_lo.amax(-1), t_hi.amin(-1)


class OccupancyGrid:
    """res^3 cells over the scene box, each holding a decayed running maximum of the density
    measured at random points inside it (as Instant-NGP and NerfAcc do). A cell is occupied
    while alpha across it, 1 - exp(-sigma * cell), could exceed the threshold; samples in
    other cells are not evaluated, their density taken as zero. Before the first update
    every cell is occupied."""

    def __init__(self, bound, res, device):
        self.bound, self.res = bound, res
        self.density = torch.zeros(res ** 3, device=device)
        self.occupied = torch.ones(res ** 3, dtype=torch.bool, device=device)

    def cell(self, pts):
        ijk = ((pts + self.bound) * (self.res / (2 * self.bound))).long().clamp(0, self.res - 1)
        return (ijk[..., 0] * self.res + ijk[..., 1]) * self.res + ijk[..., 2]

    def lookup(self, pts):
        return self.occupied[self.cell(pts)] & (pts.abs() <= self.bound).all(-1)

    def march(self, rays_o, rays_d, near, far):
        """The occupied part of each ray's segment [near, far] ([R, 1]) inside the box, read
        at res steps (about a cell each) by the cell of each step's midpoint. Returns the
        steps' edges z [R, M+1] and the ray's occupied length up to each edge, s [R, M+1]:
        a clock that runs only through occupied cells."""
        M = self.res
        z = near + (far - near) * torch.linspace(0.0, 1.0, M + 1, device=rays_o.device)
        mid = 0.5 * (z[:, 1:] + z[:, :-1])
        occ = self.occupied[self.cell(rays_o[:, None] + rays_d[:, None] * mid[..., None])]
        s = torch.cumsum(occ * (z[:, 1:] - z[:, :-1]), -1)
        return z, torch.cat([torch.zeros_like(s[:, :1]), s], -1)

    @torch.no_grad()
    def update(self, density_fn, cells, decay, thresh, chunk=65536):
        """Re-measure `cells` (flat indices), one uniformly random point in each."""
        ijk = torch.stack([cells // self.res ** 2, cells // self.res % self.res, cells % self.res], -1)
        pts = (ijk + torch.rand(ijk.shape, device=ijk.device)) * (2 * self.bound / self.res) - self.bound
        sigma = torch.cat([F.relu(density_fn(pts[k:k + chunk]).float()) for k in range(0, len(pts), chunk)])
        self.density[cells] = torch.maximum(self.density[cells] * decay, sigma)
        alpha = -torch.expm1(-self.density * (2 * self.bound / self.res))
        # below the mean too: early on, when all density is low, the grid still keeps the
        # densest cells instead of declaring the whole scene empty; and a grid that measured
        # nothing at all (all alpha 0) stays fully occupied, so training can still recover
        self.occupied = alpha >= min(thresh, alpha.mean().item())

    def state_dict(self):
        return {"bound": self.bound, "res": self.res, "density": self.density, "occupied": self.occupied}

    def load_state_dict(self, state):
        if (state["bound"], state["res"]) != (self.bound, self.res):
            raise ValueError(f"grid of {state['res']}^3 cells in +-{state['bound']}, "
                             f"expected {self.res}^3 in +-{self.bound}")
        self.density.copy_(state["density"])
        self.occupied.copy_(state["occupied"])


def update_grid(grid, model, it, cfg):
    """The grid's schedule: all cells at the first update, then every occ_every iterations
    a random 1/64 of all cells plus as many of the occupied ones (where surfaces move)."""
    n = grid.res ** 3
    device = grid.density.device
    if it == cfg.occ_warmup:
        cells = torch.arange(n, device=device)
    else:
        occ = grid.occupied.nonzero()[:, 0]
        k = max(1, n // 64)
        cells = torch.cat([torch.randint(n, (k,), device=device),
                           occ[torch.randint(len(occ), (k,), device=device)] if len(occ) else occ])
    grid.update(model["fine"].density, cells, cfg.occ_decay, cfg.occ_thresh)


# ----------------------------------------------------------------------------- render_rays
def packed(net, pts, viewdirs, flat, N):
    """net at the points pts[flat] ([R * N, 3] flattened, N samples per ray), as one batch.
    The batch is padded to a multiple of 1024 points: CPU matrix kernels are built for each
    new shape, and a different count at every step would rebuild them every time (it made
    training steps half again slower)."""
    pad = torch.cat([flat, flat[-1:].expand(-len(flat) % 1024)])   # repeats of the last point
    return net(pts[pad], viewdirs[pad // N])[:len(flat)]


def render_rays(coarse, fine, rays_o, rays_d, near, far, N_coarse, N_fine,
                perturb=True, white_bkgd=True, grid=None, T_min=0.0):
    """Coarse pass on stratified samples, inverse-CDF sampling of the coarse weights, fine
    pass on the union of both sample sets (paper section 5.2). rays_* are [R, 3].

    With an OccupancyGrid, rays are first clipped to its box, and rays that cross no
    occupied cell are not rendered at all (background colour). The rest are sampled on the
    clock s of OccupancyGrid.march, which skips empty space: the same stratified and
    inverse-CDF sampling, on the ray's occupied length instead of [near, far], so every
    sample lands where the scene is; density is zero elsewhere, so the intervals delta are
    measured on s too. With T_min > 0 samples are evaluated front to back in groups, and a
    ray stops once its transmittance T_i is below T_min (early ray termination)."""
    R = rays_o.shape[0]
    if grid is not None:
        t_in, t_out = ray_box(rays_o, rays_d, grid.bound)
        t_in, t_out = t_in.clamp(min=near), t_out.clamp(max=far)
        idx = (t_in < t_out).nonzero()[:, 0]
        z_edges, s_edges = grid.march(rays_o[idx], rays_d[idx], t_in[idx, None], t_out[idx, None])
        crosses = s_edges[:, -1] > 0
        idx, z_edges, s_edges = idx[crosses], z_edges[crosses], s_edges[crosses]
        rays_o, rays_d = rays_o[idx], rays_d[idx]
        near, far = 0.0, s_edges[:, -1:]
        # the last interval: where the grid has excluded no cell yet (before its first
        # measurement) it is the paper's infinite one, so each ray's last sample is free to
        # take the colour the ray lacks while the geometry forms (measured: +0.8 dB at
        # iteration 1250 against ending it at the box's far side); later the density
        # beyond the last occupied cell is zero, and the last interval ends there
        end = None if grid.occupied.all() else far
    viewdirs = rays_d / rays_d.norm(dim=-1, keepdim=True)
    t = torch.linspace(0.0, 1.0, N_coarse, device=rays_o.device)
    s_c = (near * (1.0 - t) + far * t).expand(rays_o.shape[0], N_coarse)
    if perturb:   # stratified: one uniform sample inside each of the N_coarse bins
        mids = 0.5 * (s_c[:, 1:] + s_c[:, :-1])
        lower = torch.cat([s_c[:, :1], mids], -1)
        upper = torch.cat([mids, s_c[:, -1:]], -1)
        s_c = lower + (upper - lower) * torch.rand_like(s_c)

    def shade(net, s):
        """Evaluate net at the samples s of the rays and volume-render them."""
        if grid is None:
            z, delta = s, intervals(s, rays_d)
        else:
            z, delta = interp(s, s_edges, z_edges), intervals(s, rays_d, end=end)
        pts = rays_o[:, None] + rays_d[:, None] * z[..., None]
        if grid is None and T_min <= 0:
            raw = net(pts, viewdirs[:, None])
        elif T_min <= 0:   # training: the occupied samples, packed into one batch for the MLP
            flat = grid.lookup(pts).flatten().nonzero()[:, 0]
            out = packed(net, pts.reshape(-1, 3), viewdirs, flat, z.shape[1])
            raw = out.new_zeros(z.numel(), 4).index_copy(0, flat, out).view(*z.shape, 4)
        else:   # rendering, without gradients: front to back, 8 samples at a time, only rays still visible
            mask = grid.lookup(pts) if grid is not None else torch.ones(z.shape, dtype=torch.bool, device=z.device)
            raw = pts.new_zeros(*z.shape, 4)   # unevaluated samples: sigma = 0, no contribution
            log_T = torch.zeros(z.shape[0], device=z.device)
            for k in range(0, z.shape[1], 8):
                m = mask[:, k:k + 8] & (log_T > math.log(T_min))[:, None]
                flat = m.flatten().nonzero()[:, 0]
                if len(flat):
                    rows, cols = flat // m.shape[1], k + flat % m.shape[1]
                    raw[rows, cols] = packed(net, pts[:, k:k + 8].reshape(-1, 3), viewdirs, flat, m.shape[1]).float()
                log_T = log_T - (F.relu(raw[:, k:k + 8, 3]) * delta[:, k:k + 8]).sum(-1)
        return volume_render(raw, z, rays_d, white_bkgd, delta=delta)

    rgb_c, _, w_c = shade(coarse, s_c)
    s_mid = 0.5 * (s_c[:, 1:] + s_c[:, :-1])
    # detach: the fine samples' placement is not a path for the coarse network's gradient
    s_f = sample_pdf(s_mid, w_c[:, 1:-1].detach(), N_fine, det=not perturb)
    rgb, depth, w = shade(fine, torch.sort(torch.cat([s_c, s_f], -1), -1).values)
    out = {"rgb_c": rgb_c, "rgb": rgb, "depth": depth, "acc": w.sum(-1)}
    if grid is None:
        return out
    # the rays not rendered: background colour, nothing accumulated
    bg = 1.0 if white_bkgd else 0.0
    full = {"rgb_c": rgb.new_full((R, 3), bg), "rgb": rgb.new_full((R, 3), bg),
            "depth": depth.new_zeros(R), "acc": depth.new_zeros(R)}
    return {k: full[k].index_put((idx,), v.to(full[k].dtype)) for k, v in out.items()}


def render_kwargs(cfg, perturb, grid=None):
    """Training (perturb) samples stochastically; rendering is deterministic and, with the
    occupancy sampler, stops rays early."""
    return dict(near=cfg.near, far=cfg.far, N_coarse=cfg.N_coarse, N_fine=cfg.N_fine, perturb=perturb,
                white_bkgd=cfg.white_bkgd, grid=grid, T_min=0.0 if perturb or grid is None else cfg.T_min)


@torch.no_grad()
def render_image(model, H, W, focal, c2w, center, chunk, dtype, **kw):
    """Render one camera in chunks of rays, deterministically. Returns rgb [H, W, 3],
    depth [H, W] and acc [H, W] on the CPU."""
    rays_o, rays_d = get_rays(H, W, focal, c2w, center)
    rays_o, rays_d = rays_o.reshape(-1, 3), rays_d.reshape(-1, 3)
    outs = []
    with autocast(rays_o.device, dtype):
        for k in range(0, rays_o.shape[0], chunk):
            out = render_rays(model["coarse"], model["fine"], rays_o[k:k + chunk], rays_d[k:k + chunk], **kw)
            outs.append([out["rgb"].float().cpu(), out["depth"].float().cpu(), out["acc"].float().cpu()])
    rgb, depth, acc = (torch.cat(x) for x in zip(*outs))
    return rgb.reshape(H, W, 3).clamp(0, 1), depth.reshape(H, W), acc.reshape(H, W)


# ----------------------------------------------------------------------------- EMA and LR schedule
class EMA:
    """Exponential moving average of the weights. The effective decay ramps up as
    min(decay, (1 + n) / (10 + n)) after n updates, so a short run's average is not
    dominated by the random initialisation (0.9999 remembers ~10k steps)."""

    def __init__(self, model, decay):
        self.decay = decay
        self.n = 0
        self.shadow = deepcopy(model).eval().requires_grad_(False)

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


def get_lr(i, cfg):
    """Linear warm-up to cfg.lr over warmup_iters, times an exponential decay of 10x every
    lr_decay thousand iterations (the paper's 5e-4 -> 5e-5 schedule)."""
    warmup = min(1.0, (i + 1) / cfg.warmup_iters) if cfg.warmup_iters > 0 else 1.0
    return cfg.lr * warmup * 0.1 ** (i / (cfg.lr_decay * 1000))


# ----------------------------------------------------------------------------- metrics
def psnr(img, gt):
    return (-10.0 * torch.log10(F.mse_loss(img.float(), gt.float()))).item()


def ssim(img, gt):
    """SSIM (Wang et al., 2004) with the standard 11x11 Gaussian window, sigma 1.5,
    K1 = 0.01, K2 = 0.03, on images in [0, 1], averaged over channels and valid pixels.
    In float64: the variances are differences of nearly equal moments. Images smaller than
    11 pixels use the largest odd window that fits."""
    x = img.double().permute(2, 0, 1)[:, None]   # [3, 1, H, W]
    y = gt.double().permute(2, 0, 1)[:, None]
    size = min(11, x.shape[-2] - 1 + x.shape[-2] % 2, x.shape[-1] - 1 + x.shape[-1] % 2)
    g = torch.exp(-(torch.arange(size, dtype=torch.float64) - size // 2) ** 2 / (2 * 1.5 ** 2))
    g = g / g.sum()
    win = (g[:, None] * g[None, :])[None, None]

    def blur(t):
        return F.conv2d(t, win)
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x ** 2
    var_y = blur(y * y) - mu_y ** 2
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return s.mean().item()


# ----------------------------------------------------------------------------- files: runs, logs, checkpoints, images, video
def run_dir(cfg):
    return os.path.join(cfg.out_dir, cfg.run_name or os.path.basename(os.path.normpath(cfg.scene_dir)))


def append_metrics(path, record):
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def save_checkpoint(state, path, *copies):
    """Serialize state once to path, and copy the file to each of `copies`. Atomic: each
    file is written under a temporary name, then renamed, so a crash never leaves a half
    file."""
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)
    for copy in copies:
        shutil.copyfile(path, copy + ".tmp")
        os.replace(copy + ".tmp", copy)


def load_checkpoint(path):
    if not os.path.isfile(path):
        raise UserError(f"checkpoint {path} not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"checkpoint {path} cannot be read ({type(e).__name__}): is it a truncated or foreign file?")
    if not isinstance(ckpt, dict):
        raise UserError(f"checkpoint {path} holds no mini-NeRF config (it is a {type(ckpt).__name__})")
    return ckpt


def architecture_error(path, e):
    first = (str(e).splitlines() or [type(e).__name__])[0]
    return UserError(f"checkpoint {path} does not match the architecture of its config: {first}")


def config_from_checkpoint(path, ckpt, overrides=None):
    """The run's own config, plus any overrides from the command line."""
    try:
        cfg = Config(**ckpt["config"])
    except (KeyError, TypeError) as e:
        raise UserError(f"checkpoint {path} holds no mini-NeRF config ({type(e).__name__}: {e})")
    for k, v in (overrides or {}).items():
        setattr(cfg, k, v)
    check_config(cfg)
    return cfg


def model_from_checkpoint(path, overrides=None):
    """Rebuild the networks from the checkpoint's own config, with its EMA weights."""
    ckpt = load_checkpoint(path)
    cfg = config_from_checkpoint(path, ckpt, overrides)
    model = make_model(cfg)
    try:
        model.load_state_dict(ckpt["ema"]["shadow"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise architecture_error(path, e)
    return cfg, model, ckpt


def grid_from_checkpoint(ckpt, cfg, device, path="the checkpoint"):
    if cfg.sampler != "occupancy":
        return None
    grid = OccupancyGrid(cfg.bound, cfg.occ_res, device)
    try:
        grid.load_state_dict(ckpt["grid"])
    except (KeyError, ValueError) as e:
        raise UserError(f"{path} holds no occupancy grid that fits its config ({e})")
    return grid


def restore_run(path, overrides):
    """What eval and render start from: the run's config, its EMA networks and occupancy
    grid on the run's device, the checkpoint, and the device and precision."""
    cfg, model, ckpt = model_from_checkpoint(path, overrides)
    device = pick_device(cfg.device)
    dtype = pick_precision(cfg.precision, device)
    return cfg, model.to(device), grid_from_checkpoint(ckpt, cfg, device, path), ckpt, device, dtype


def to_uint8(img):
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()


def save_video(path, frames, fps):
    # H.264 in yuv420p needs even sizes: repeat the last row / column of odd-sized frames
    H, W = frames[0].shape[:2]
    frames = [np.pad(f, ((0, H % 2), (0, W % 2), (0, 0)), mode="edge") for f in frames]
    imageio.mimwrite(path, frames, fps=fps, quality=8, macro_block_size=1)


# ----------------------------------------------------------------------------- train / eval / render
def orbit(model, cfg, views, device, dtype, n_frames, grid=None):
    """A 360-degree orbit at elevation -30 degrees, radius 4, as uint8 frames, with the
    intrinsics (size, focal, principal point) of `views`."""
    frames = []
    for theta in np.linspace(-180.0, 180.0, n_frames + 1)[:-1]:
        c2w = pose_spherical(float(theta), -30.0, 4.0).to(device)
        rgb, _, _ = render_image(model, views.H, views.W, views.focal, c2w, views.center, cfg.chunk, dtype,
                                 **render_kwargs(cfg, False, grid))
        frames.append(to_uint8(rgb))
    return frames


def evaluate(model, views, cfg, device, dtype, out_dir=None, grid=None):
    """PSNR and SSIM of deterministic renders against held-out views and, where the views
    have ground-truth depth, the mean absolute z-depth error on the pixels whose
    ground-truth alpha is above 0.5 (the surface covers most of the pixel: elsewhere depth
    is undefined or mixed). With out_dir, also writes prediction | ground truth | depth
    side by side for each view."""
    per_view = []
    for k in range(len(views.poses)):
        t0 = time.perf_counter()
        rgb, depth, acc = render_image(model, views.H, views.W, views.focal, views.poses[k].to(device),
                                       views.center, cfg.chunk, dtype, **render_kwargs(cfg, False, grid))
        seconds = time.perf_counter() - t0
        gt = views.images[k]
        per_view.append({"view": k * cfg.testskip, "psnr": psnr(rgb, gt), "ssim": ssim(rgb, gt), "seconds": seconds})
        opaque = views.alphas[k] > 0.5
        if views.depths is not None and opaque.any():
            per_view[-1]["depth_mae"] = (depth[opaque] - views.depths[k][opaque]).abs().mean().item()
        if out_dir:
            disp = (1.0 - (depth - cfg.near) / (cfg.far - cfg.near)).clamp(0, 1) * acc   # near: bright
            side = torch.cat([rgb, gt, disp[..., None].expand(-1, -1, 3)], 1)
            imageio.imwrite(os.path.join(out_dir, f"r_{k * cfg.testskip:03d}.png"), to_uint8(side))
    mean = {m: float(np.mean([v[m] for v in per_view])) for m in ("psnr", "ssim", "seconds")}
    r = {"psnr": mean["psnr"], "ssim": mean["ssim"], "seconds_per_image": mean["seconds"], "views": per_view}
    if any("depth_mae" in v for v in per_view):
        r["depth_mae"] = float(np.mean([v["depth_mae"] for v in per_view if "depth_mae" in v]))
    return r


def depth_text(r):
    return f" | depth error {r['depth_mae']:.3f}" if "depth_mae" in r else ""


def sample_batch(views, n, device, crop_frac=None):
    """n random pixels from all training images (only their central crop_frac while
    pre-cropping), with their rays made on the fly from the (image, pixel) indices."""
    N, H, W = views.images.shape[:3]
    img = torch.randint(N, (n,), device=device)
    if crop_frac is None:
        j = torch.randint(H, (n,), device=device)
        i = torch.randint(W, (n,), device=device)
    else:
        dh, dw = max(1, int(H / 2 * crop_frac)), max(1, int(W / 2 * crop_frac))
        j = H // 2 - dh + torch.randint(2 * dh, (n,), device=device)
        i = W // 2 - dw + torch.randint(2 * dw, (n,), device=device)
    rays_o, rays_d = pixel_rays(i.float(), j.float(), views.focal, views.center, views.poses[img])
    return rays_o, rays_d, views.images[img, j, i].float()


class NonFiniteError(RuntimeError):
    pass


def rng_state(device):
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state()
    elif device.type == "mps":
        state["mps"] = torch.mps.get_rng_state()
    return state


def set_rng_state(state, device):
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"])
    elif device.type == "mps" and "mps" in state:
        torch.mps.set_rng_state(state["mps"])


def train_step(model, opt, scaler, views, cfg, i, device, dtype, grid=None):
    """One step of Adam on L = |C_c - C|^2 + |C_f - C|^2 over a batch of random rays.
    Returns (loss, fine loss, lr)."""
    lr = get_lr(i, cfg)
    for g in opt.param_groups:
        g["lr"] = lr
    crop = cfg.precrop_frac if i < cfg.precrop_iters and cfg.precrop_frac < 1 else None
    rays_o, rays_d, target = sample_batch(views, cfg.batch_rays, device, crop)
    with autocast(device, dtype):
        res = render_rays(model["coarse"], model["fine"], rays_o, rays_d, **render_kwargs(cfg, True, grid))
    loss_c = F.mse_loss(res["rgb_c"].float(), target)
    loss_f = F.mse_loss(res["rgb"].float(), target)
    loss = loss_c + loss_f
    if not torch.isfinite(loss):
        raise NonFiniteError(f"iteration {i + 1}: the loss is {loss.item()}; the network's output "
                             f"overflowed (try --precision fp32 or a lower --lr)")
    opt.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    # with fp16 the GradScaler skips steps with inf gradients and lowers its scale
    if not scaler.is_enabled():
        grads = [p.grad.norm() for p in model.parameters() if p.grad is not None]
        if grads and not torch.isfinite(torch.stack(grads).sum()):
            raise NonFiniteError(f"iteration {i + 1}: non-finite gradients with a finite loss "
                                 f"(try --precision fp32 or a lower --lr)")
    scaler.step(opt)
    scaler.update()
    return loss, loss_f, lr


def train(cfg, resume=None):
    check_config(cfg)
    device = pick_device(cfg.device)
    dtype = pick_precision(cfg.precision, device)
    train_views = load_blender(cfg.scene_dir, "train", cfg.res, cfg.white_bkgd)
    test_views = load_blender(cfg.scene_dir, "test", cfg.res, cfg.white_bkgd, skip=cfg.testskip)
    # the training images are held once, in half precision; rays are made per batch from
    # (image, pixel) indices rather than cached for every pixel
    train_views.images, train_views.poses = train_views.images.to(device, torch.float16), train_views.poses.to(device)
    out = run_dir(cfg)
    os.makedirs(out, exist_ok=True)
    metrics_path = os.path.join(out, "metrics.jsonl")

    torch.manual_seed(cfg.seed)
    model = make_model(cfg).to(device)
    ema = EMA(model, cfg.ema_decay)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999), eps=1e-7)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    grid = OccupancyGrid(cfg.bound, cfg.occ_res, device) if cfg.sampler == "occupancy" else None
    start, train_time = 0, 0.0
    if resume:
        state = load_checkpoint(resume)
        try:
            if grid is not None:
                grid.load_state_dict(state["grid"])
            model.load_state_dict(state["model"])
            ema.load_state_dict(state["ema"])
            opt.load_state_dict(state["optimizer"])
            scaler.load_state_dict(state["scaler"])
            start, train_time = state["iter"], state["train_time"]
            set_rng_state(state["rng"], device)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise architecture_error(resume, e)
    start_time = train_time
    # the PSNR of predicting only the background: a run stuck there has collapsed
    bg = 1.0 if cfg.white_bkgd else 0.0
    bg_psnr = psnr(torch.full_like(train_views.images, bg), train_views.images)
    print(f"mini-NeRF | {device.type} {precision_name(dtype)} | {cfg.sampler} sampler | {len(train_views.poses)} train views "
          f"{train_views.H}x{train_views.W} | {len(test_views.poses)} test views | run dir {out}")

    def checkpoint(it):
        params = list(model.parameters()) + list(ema.shadow.parameters())
        if not all(torch.isfinite(p).all() for p in params):
            raise NonFiniteError(f"iteration {it}: non-finite weights, checkpoint not written")
        state = {"iter": it, "train_time": train_time, "config": asdict(cfg), "model": model.state_dict(),
                 "ema": ema.state_dict(), "optimizer": opt.state_dict(), "scaler": scaler.state_dict(),
                 "rng": rng_state(device), **({"grid": grid.state_dict()} if grid is not None else {})}
        save_checkpoint(state, os.path.join(out, f"ckpt_{it:06d}.pt"), os.path.join(out, "latest.pt"))

    recent = []
    pbar = tqdm(range(start, cfg.n_iters), initial=start, total=cfg.n_iters, dynamic_ncols=True)
    for i in pbar:
        t0 = time.perf_counter()
        loss, loss_f, lr = train_step(model, opt, scaler, train_views, cfg, i, device, dtype, grid)
        ema.update(model)
        it = i + 1
        if grid is not None and it >= cfg.occ_warmup and (it - cfg.occ_warmup) % cfg.occ_every == 0:
            with autocast(device, dtype):
                update_grid(grid, model, it, cfg)
        train_time += time.perf_counter() - t0

        train_psnr = -10.0 * math.log10(max(loss_f.item(), 1e-10))
        recent.append(train_psnr)
        out_of_time = cfg.time_budget > 0 and train_time >= cfg.time_budget
        last = it == cfg.n_iters or out_of_time
        if it % cfg.i_print == 0 or last:
            mean_psnr = sum(recent) / len(recent)
            recent = []
            rays_s = (it - start) * cfg.batch_rays / max(train_time - start_time, 1e-9)
            pbar.set_postfix(loss=f"{loss.item():.4f}", train_psnr=f"{mean_psnr:.2f}", lr=f"{lr:.2e}",
                             rays_s=f"{rays_s:.0f}")
            occupied = {"occupied": grid.occupied.float().mean().item()} if grid is not None else {}
            tqdm.write(f"iter {it:06d} | loss {loss.item():.4f} | train-batch psnr {mean_psnr:.2f} dB | "
                       f"lr {lr:.2e} | {train_time:.0f}s | {rays_s:.0f} rays/s"
                       + (f" | {occupied['occupied']:.1%} of cells occupied" if occupied else ""))
            append_metrics(metrics_path, {"iter": it, "time": train_time, "loss": loss.item(),
                                          "train_psnr": mean_psnr, "lr": lr, **occupied})
            if start < cfg.collapse_check <= it < cfg.collapse_check + cfg.i_print and mean_psnr < bg_psnr + 1.0:
                tqdm.write(f"warning: train PSNR {mean_psnr:.2f} dB after {it} iterations is at the "
                           f"background-only level ({bg_psnr:.2f} dB): the scene may have collapsed to empty "
                           f"space; try a longer --precrop_iters or a different --seed")
        if it % cfg.i_test == 0 or last:
            r = evaluate(ema.shadow, test_views, cfg, device, dtype, grid=grid)
            tqdm.write(f"iter {it:06d} | TEST psnr {r['psnr']:.2f} dB | ssim {r['ssim']:.4f}{depth_text(r)} | "
                       f"{r['seconds_per_image']:.2f} s/image (EMA weights, {len(test_views.poses)} test views)")
            append_metrics(metrics_path, {"iter": it, "time": train_time, "test_psnr": r["psnr"],
                                          "test_ssim": r["ssim"], "seconds_per_image": r["seconds_per_image"],
                                          **({"test_depth_mae": r["depth_mae"]} if "depth_mae" in r else {})})
        if it % cfg.i_video == 0 or last:
            frames = orbit(ema.shadow, cfg, test_views, device, dtype, 24, grid)
            save_video(os.path.join(out, f"video_{it:06d}.mp4"), frames, fps=24)
        if it % cfg.i_save == 0 or last:
            checkpoint(it)
        if out_of_time:
            tqdm.write(f"time budget of {cfg.time_budget:.0f}s of training reached at iteration {it}")
            break
    pbar.close()
    return out


def run_eval(path, overrides):
    cfg, model, grid, ckpt, device, dtype = restore_run(path, overrides)
    views = load_blender(cfg.scene_dir, "test", cfg.res, cfg.white_bkgd, skip=cfg.testskip)
    out_dir = os.path.join(os.path.dirname(path) or ".", f"eval_{ckpt['iter']:06d}")
    os.makedirs(out_dir, exist_ok=True)
    r = evaluate(model, views, cfg, device, dtype, out_dir, grid)
    r.update(checkpoint=path, iter=ckpt["iter"], device=device.type, precision=precision_name(dtype))
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(r, f, indent=1)
    print(f"test PSNR {r['psnr']:.2f} dB | SSIM {r['ssim']:.4f}{depth_text(r)} | {r['seconds_per_image']:.2f} s/image | "
          f"{len(views.poses)} views -> {out_dir}")
    return r


def run_render(path, overrides, n_frames=120, fps=30):
    if n_frames < 1 or fps < 1:
        raise UserError(f"--n_frames and --fps must be positive, got {n_frames} and {fps}")
    cfg, model, grid, ckpt, device, dtype = restore_run(path, overrides)
    # the test cameras' intrinsics and image size at the run's resolution (one view read)
    views = load_blender(cfg.scene_dir, "test", cfg.res, cfg.white_bkgd, skip=sys.maxsize)
    frames = orbit(model, cfg, views, device, dtype, n_frames, grid)
    path_out = os.path.join(os.path.dirname(path) or ".", f"orbit_{ckpt['iter']:06d}.mp4")
    save_video(path_out, frames, fps)
    print(f"wrote {path_out} ({n_frames} frames at {fps} fps)")
    return path_out


# ----------------------------------------------------------------------------- the real dataset: download
SPLITS = ("train", "val", "test")
DOWNLOAD_TRIES = 3   # connections per run; an interrupted one resumes where it stopped


def no_network(url, e):
    return UserError(f"cannot reach {urllib.parse.urlparse(url).netloc} ({getattr(e, 'reason', e)}): without a "
                     f"network, try the built-in scene (--scene_dir builtin) or get the scene by hand as "
                     f"data/README.md explains")


def fetch(url, dest):
    """Download url to dest with a progress bar. Bytes arrive in dest.part, which an HTTP
    Range request continues after an interruption (in this run or a later one); only a
    whole file is renamed to dest."""
    part = dest + ".part"
    for _ in range(DOWNLOAD_TRIES):
        have = os.path.getsize(part) if os.path.isfile(part) else 0
        request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
        try:
            response = urllib.request.urlopen(request, timeout=60)
        except urllib.error.HTTPError as e:
            if e.code == 416 and have:   # nothing left to send: the part is whole
                os.replace(part, dest)
                return dest
            raise UserError(f"{url} answered HTTP {e.code} {e.reason}")
        except (urllib.error.URLError, OSError) as e:
            raise no_network(url, e)
        with response:
            if response.status != 206:   # the server sends the whole file: start again
                have = 0
            size = response.headers.get("Content-Length")
            total = have + int(size) if size else None
            got = have
            os.makedirs(os.path.dirname(dest) or ".", exist_ok=True)
            with open(part, "ab" if have else "wb") as f, tqdm(total=total, initial=have, unit="B", unit_scale=True,
                                                               desc=os.path.basename(dest)) as bar:
                try:
                    while chunk := response.read(1 << 20):
                        f.write(chunk)
                        bar.update(len(chunk))
                        got += len(chunk)
                except (OSError, http.client.HTTPException):
                    pass                 # an interrupted transfer: what arrived is kept
        if total is None or got >= total:
            os.replace(part, dest)
            return dest
        tqdm.write(f"download interrupted at {got} of {total} bytes: resuming")
    raise UserError(f"the download of {url} was interrupted {DOWNLOAD_TRIES} times; {part} keeps the "
                    f"{got} bytes so far: run the same command again to resume")


def extract_scene(archive, scene, dest):
    """Check that the zip archive holds the scene's three transforms files and every image
    they name, then extract that scene alone into a temporary folder renamed to dest."""
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as e:
        os.remove(archive)
        raise UserError(f"{archive} is not a zip archive ({e}); it was removed: run the command again to fetch it anew")
    with zf:
        names = set(zf.namelist())
        roots = sorted(n[:-len("transforms_train.json")] for n in names if n.endswith(f"/{scene}/transforms_train.json")
                       or n == f"{scene}/transforms_train.json")
        if not roots:
            held = sorted({n.split("/")[-2] for n in names if n.endswith("/transforms_train.json")})
            raise UserError(f"{archive} holds no scene {scene!r} (it holds: {', '.join(held) or 'none'})")
        prefix = next((r for r in roots if "nerf_synthetic/" in r), roots[0])
        for split in SPLITS:
            name = prefix + f"transforms_{split}.json"
            try:
                frames = json.loads(zf.read(name))["frames"]
                wanted = [posixpath.normpath(prefix + fr["file_path"]) for fr in frames]
            except (KeyError, TypeError, ValueError, zipfile.BadZipFile) as e:
                raise UserError(f"{archive}: {name} is missing or not a transforms file ({type(e).__name__})")
            for w in wanted:
                if w not in names and w + ".png" not in names:
                    raise UserError(f"{archive} is incomplete: {name} names {w} but the archive lacks it")
        tmp = f"{dest}.tmp{os.getpid()}"
        try:
            for name in sorted(names):
                rel = name[len(prefix):].split("/")
                if not name.startswith(prefix) or name.endswith("/") or ".." in rel:
                    continue
                os.makedirs(os.path.join(tmp, *rel[:-1]), exist_ok=True)
                with zf.open(name) as src, open(os.path.join(tmp, *rel), "wb") as out:
                    shutil.copyfileobj(src, out)   # reading to the end checks the member's CRC
            os.rename(tmp, dest)
        except zipfile.BadZipFile as e:
            raise UserError(f"{archive} is damaged ({e}): remove it and run the command again")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def download_scene(scene, url):
    """`download <scene>`: fetch the archive at url once (kept in DATA_DIR for later scenes)
    and extract the scene to DATA_DIR/nerf_synthetic/<scene>."""
    if not scene or scene != os.path.basename(scene) or scene in (".", ".."):
        raise UserError(f"download needs a scene name such as lego, got {scene!r}")
    dest = os.path.join(DATA_DIR, "nerf_synthetic", scene)
    if os.path.isdir(dest):
        print(f"{dest} is already there")
        return dest
    archive = os.path.join(DATA_DIR, posixpath.basename(urllib.parse.urlparse(url).path) or "download.zip")
    if not os.path.isfile(archive):
        fetch(url, archive)
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    extract_scene(archive, scene, dest)
    print(f"{scene} is in {dest}: train on it with --scene_dir {dest}")
    return dest


# ----------------------------------------------------------------------------- command line
COMMANDS = {"train": {"--resume": str}, "eval": {"--checkpoint": str},
            "render": {"--checkpoint": str, "--n_frames": int, "--fps": int}, "download": {}}


def parse_value(name, text, typ):
    if typ is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise UserError(f"--{name} expects a boolean (true/false), got {text!r}")
    try:
        return typ(text)
    except ValueError:
        raise UserError(f"--{name} expects {typ.__name__}, got {text!r}")


def parse_args(argv):
    """[command] [--option value ...]: the command's own options, then any Config field.
    Returns (command, options, Config overrides)."""
    cmd = "train"
    if argv and not argv[0].startswith("-"):
        cmd, argv = argv[0], argv[1:]
    if cmd not in COMMANDS:
        raise UserError(f"unknown command {cmd!r}: use one of {', '.join(COMMANDS)}")
    types = {f.name: f.type for f in fields(Config)}
    opts, overrides = {}, {}
    if cmd == "download":   # download [scene] [--data_url URL]
        opts["scene"] = "lego"
        if argv and not argv[0].startswith("-"):
            opts["scene"], argv = argv[0], argv[1:]
    for k in range(0, len(argv), 2):
        key = argv[k]
        if not key.startswith("--"):
            raise UserError(f"expected --name value, got {key!r}")
        if k + 1 >= len(argv):
            raise UserError(f"{key} needs a value")
        name, text = key[2:], argv[k + 1]
        if key in COMMANDS[cmd]:
            opts[name] = parse_value(name, text, COMMANDS[cmd][key])
        elif name in types:
            overrides[name] = parse_value(name, text, types[name])
        else:
            raise UserError(f"unknown setting --{name}: not an option of {cmd!r} nor a Config field")
    if cmd in ("eval", "render") and "checkpoint" not in opts:
        raise UserError(f"{cmd} needs --checkpoint PATH")
    return cmd, opts, overrides


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "-h" in argv or "--help" in argv:
        print(__doc__ + "\nSettings (--name value, after the command; defaults in brackets):\n" +
              "\n".join(f"  --{f.name} [{f.default}]" for f in fields(Config)))
        return 0
    try:
        cmd, opts, overrides = parse_args(argv)
        if cmd == "train":
            if "resume" in opts:    # a resumed run keeps its own config, plus any overrides
                cfg = config_from_checkpoint(opts["resume"], load_checkpoint(opts["resume"]), overrides)
            else:
                cfg = Config(**overrides)
            train(cfg, resume=opts.get("resume"))
        elif cmd == "eval":
            run_eval(opts["checkpoint"], overrides)
        elif cmd == "download":
            download_scene(opts["scene"], Config(**overrides).data_url)
        else:
            run_render(opts["checkpoint"], overrides, opts.get("n_frames", 120), opts.get("fps", 30))
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NonFiniteError as e:
        print(f"error: training stopped: {e}; the last checkpoint on disk is finite", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
