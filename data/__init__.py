"""Scene readers, one module a format, and the scripts that prepare scenes (data/README.md).

    from data import blender, llff    # blender.load(scene_dir, split, res, background), llff.load(...)

Each reader's load gives a split's views alike, as torch tensors: images [N, H, W, 3], alphas
[N, H, W], camera-to-world poses [N, 4, 4] (OpenGL axes), the cameras (height, width, intrinsics
[N, 4]: fx, fy, cx, cy in pixels, the lens (data/lens.py: (k1, k2, p1, p2, k3) [N, 5], a fisheye's
(k1, k2, k3, k4) [N, 4]) or None, and for a capture the scene's NDC projection scale (2 fx / width,
2 fy / height) or None) and depths [N, H, W] or None.
Every reader reports bad input as a DataError naming the file: one line, exit code 2.
"""

import argparse
import functools
import glob
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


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


def scene_parser(doc):
    """A reader's command line, `python data/<reader>.py SCENE_DIR`: the module's docstring as its help."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene_dir")
    return p


# Pillow decodes 16-bit colour PNGs to 8 bits; the same file decoded as little-endian gives the low bytes
SIXTEEN_BIT = {"RGB;16B": "RGB;16L", "RGBA;16B": "RGBA;16L"}


def pixels(fname):
    """An image file's pixels as numpy [H, W] or [H, W, C] at their bit depth, palettes looked up with
    their transparency and CMYK as RGB. They are the pixels as stored, not turned by an EXIF orientation:
    COLMAP reads them so, and its cameras are of them."""
    with Image.open(fname) as im:
        raw = im.tile[0][3] if im.format == "PNG" and len(im.tile) == 1 else None
        if raw in SIXTEEN_BIT:
            with Image.open(fname) as low:
                low.tile = [(*low.tile[0][:3], SIXTEEN_BIT[raw])]
                return np.asarray(im, dtype=np.uint16) << 8 | np.asarray(low, dtype=np.uint16)
        if im.mode in ("P", "PA"):
            im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info else "RGB")
        elif im.mode == "CMYK":  # ink, not alpha: Pillow's conversion also undoes Adobe's inverted CMYK
            im = im.convert("RGB")
        return np.asarray(im)


def image_size(fname):
    """(width, height) of an image file from its header alone (pixels' size)."""
    try:
        with Image.open(fname) as im:
            return im.size
    except Exception as e:
        raise DataError(
            f"{fname} cannot be read as an image ({type(e).__name__}): is it truncated or not an image?"
        ) from None


def read_rgba(fname):
    """An image file (pixels) as float32 RGBA [H, W, 4] in [0, 1]. Grey and RGB images are opaque;
    integer pixels are scaled by their type's maximum: 16-bit grey, RGB and RGBA PNGs keep their
    precision (16-bit grey + alpha is read at 8 bits). The result is written in place, one frame's
    floats: a phone's 12-megapixel photograph is read in 200 MB."""
    try:
        img = pixels(fname)
    except Exception as e:
        raise DataError(
            f"{fname} cannot be read as an image ({type(e).__name__}): is it truncated or not an image?"
        ) from None
    if img.dtype not in (np.bool_, np.uint8, np.uint16):
        raise DataError(f"{fname} has {img.dtype} pixels: only 8- and 16-bit integer images can be read")
    img = img[..., None] if img.ndim == 2 else img
    if img.ndim != 3 or img.shape[-1] not in (1, 2, 3, 4):
        raise DataError(f"{fname} has shape {img.shape}: expected grey, grey+alpha, RGB or RGBA pixels")
    top = 1 if img.dtype == np.bool_ else np.iinfo(img.dtype).max
    x = np.empty(img.shape[:2] + (4,), np.float32)
    x[..., :3] = img[..., :3] if img.shape[-1] >= 3 else img[..., :1]
    x[..., 3] = img[..., -1] if img.shape[-1] in (2, 4) else top
    x /= top
    return x


# a layout, and the files that mark it (any one; glob patterns, as COLMAP's mapper numbers its models;
# the first is named in messages)
LAYOUTS = {
    "blender": [f"transforms_{split}.json" for split in ("train", "val", "test")] + ["transforms.json"],
    "llff": ["poses_bounds.npy"],
    "colmap": [f"sparse/{sub}cameras.{ext}" for sub in ("0/", "[0-9]*/", "") for ext in ("bin", "txt")],
}


def layout(scene_dir):
    """The layout of a scene's folder, from the files that mark it (LAYOUTS)."""
    if not os.path.isdir(scene_dir):
        raise DataError(
            f"scene directory {scene_dir!r} not found: download the NeRF synthetic scenes "
            f"(python data/nerf_synthetic/prepare.py lego) or put lego there by hand "
            f"(data/README.md explains the layouts), or try --scene_dir builtin"
        )
    root = glob.escape(scene_dir)
    found = [
        name
        for name, marks in LAYOUTS.items()
        if any(os.path.isfile(f) for mark in marks for f in glob.glob(os.path.join(root, mark)))
    ]
    if not found:
        looked = " or ".join(f"{files[0]} ({name})" for name, files in LAYOUTS.items())
        empty = "is empty" if not os.listdir(scene_dir) else "holds no scene"
        raise DataError(f"scene directory {scene_dir!r} {empty}: looked for {looked}")
    return found[0]


def shrink(x, height, width):
    """A straight-alpha image x [H, W, C] (torch; alpha is channel 3, and the channels after it, as depth,
    are weighed by it as colour is) area-averaged to height x width: every channel times alpha averaged,
    then divided by the averaged alpha (0 where that is 0), as compositing on any background and then
    averaging would give. An image already that size is x itself; x is overwritten, not copied (readers
    shrink each frame of a capture as it is read: 75 of a phone's 4032x3024 photos would fill 15 GB)."""
    if x.shape[:2] == (height, width):
        return x
    a = x[..., 3:4]
    x[..., :3].mul_(a)
    x[..., 4:].mul_(a)
    x = F.interpolate(x.permute(2, 0, 1)[None], size=(height, width), mode="area")[0].permute(1, 2, 0).contiguous()
    a = x[..., 3:4].clone()
    x.div_(torch.where(a > 0, a, 1.0))
    x[..., 3:4] = a
    return x


def composite(x, background):
    """Straight-alpha RGBA x [..., 4] (torch) as its colour on a grey background, then its alpha, in place."""
    a = x[..., 3:]
    x[..., :3].mul_(a).add_((1.0 - a) * background)
    return x


def scaled(intrinsics, w, h, width, height):
    """Intrinsics (fx, fy, cx, cy) in pixels of a w x h image, for that image at width x height: the
    angles hold at any size."""
    sx, sy = width / w, height / h
    return intrinsics[0] * sx, intrinsics[1] * sy, intrinsics[2] * sx, intrinsics[3] * sy
