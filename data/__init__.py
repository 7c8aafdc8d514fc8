"""Scene readers, one module a format, and the scripts that prepare scenes (data/README.md).

    from data import blender          # blender.load(scene_dir, split, res, background)

Every reader reports bad input as a DataError naming the file: one line, exit code 2.
"""

import imageio.v2 as imageio
import numpy as np


class DataError(Exception):
    """A scene that cannot be read as it is: reported as one line, exit code 2."""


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
