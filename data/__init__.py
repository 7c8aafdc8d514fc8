"""Scene readers, one module a format, and the scripts that prepare scenes (data/README.md).

    from data import blender, llff    # blender.load(scene_dir, split, res, background), llff.load(...)

Each reader's load gives a split's views alike, as torch tensors: images [N, H, W, 3], alphas
[N, H, W], camera-to-world poses [N, 4, 4] (OpenGL axes), the cameras (height, width, intrinsics
[N, 4]: fx, fy, cx, cy in pixels, the lens (data/lens.py: (k1, k2, p1, p2, k3) [N, 5], a fisheye's
(k1, k2, k3, k4) [N, 4]) or None, and for a capture the scene's NDC projection scale (2 fx / width,
2 fy / height) or None) and depths [N, H, W] or None.
Every reader reports bad input as a DataError naming the file: one line, exit code 2.
"""

import functools
import os
import sys

import imageio.v2 as imageio
import numpy as np
import torch
import torch.nn.functional as F


class DataError(Exception):
    """A scene that cannot be read as it is: reported as one line, exit code 2."""


def script(main):
    """A reader's or preparer's main(argv) as a script's: a DataError is one error line, exit code 2."""

    @functools.wraps(main)
    def run(argv=None):
        try:
            return main(argv)
        except DataError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    return run


def read_rgba(fname):
    """An image file as float32 RGBA [H, W, 4] in [0, 1]. Grey and RGB images are opaque;
    integer pixels are scaled by their type's maximum (16-bit PNGs keep their precision)."""
    try:
        img = np.asarray(imageio.imread(fname))
    except Exception as e:
        raise DataError(
            f"{fname} cannot be read as an image ({type(e).__name__}): is it truncated or not an image?"
        ) from None
    if img.dtype not in (np.bool_, np.uint8, np.uint16):
        raise DataError(f"{fname} has {img.dtype} pixels: only 8- and 16-bit integer images can be read")
    img = img[..., None] if img.ndim == 2 else img
    if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4):
        raise DataError(f"{fname} has shape {img.shape}: expected grey, grey+alpha, RGB or RGBA pixels")
    x = img.astype(np.float32) / (1.0 if img.dtype == np.bool_ else np.iinfo(img.dtype).max)
    rgb = x[..., :3] if x.shape[-1] >= 3 else np.repeat(x[..., :1], 3, -1)
    alpha = x[..., -1:] if x.shape[-1] in (2, 4) else np.ones_like(x[..., :1])
    return np.concatenate([rgb, alpha], -1)


# a layout, and the files that mark it (any one)
LAYOUTS = {
    "blender": [f"transforms_{split}.json" for split in ("train", "val", "test")] + ["transforms.json"],
    "llff": ["poses_bounds.npy"],
    "colmap": [f"sparse/{sub}cameras.{ext}" for sub in ("0/", "") for ext in ("bin", "txt")],
}


def layout(scene_dir):
    """The layout of a scene's folder, from the files that mark it (LAYOUTS)."""
    if not os.path.isdir(scene_dir):
        raise DataError(
            f"scene directory {scene_dir!r} not found: download the NeRF synthetic scenes "
            f"(python data/nerf_synthetic/prepare.py lego) or put lego there by hand "
            f"(data/README.md explains the layouts), or try --scene_dir builtin"
        )
    found = [name for name, files in LAYOUTS.items() if any(os.path.isfile(os.path.join(scene_dir, f)) for f in files)]
    if not found:
        looked = " or ".join(f"{files[0]} ({name})" for name, files in LAYOUTS.items())
        empty = "is empty" if not os.listdir(scene_dir) else "holds no scene"
        raise DataError(f"scene directory {scene_dir!r} {empty}: looked for {looked}")
    return found[0]


def resize(x, intrinsics, width):
    """Images x [N, H, W, C] (torch) area-downsampled to `width` (its height in proportion), and their
    intrinsics [N, 4] (fx, fy, cx, cy in pixels) scaled with them: the angles hold at any size. Images
    already `width` wide are left untouched."""
    height, w = x.shape[1:3]
    if width > w:
        raise DataError(f"res={width} is larger than the images' width {w}: no upsampling")
    if width != w:
        x = F.interpolate(x.permute(0, 3, 1, 2), size=(round(height * width / w), width), mode="area")
        x = x.permute(0, 2, 3, 1).contiguous()
    sx, sy = width / w, x.shape[1] / height
    return x, intrinsics * torch.tensor([sx, sy, sx, sy], dtype=intrinsics.dtype)
