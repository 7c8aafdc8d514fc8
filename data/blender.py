"""Read and check a scene in the NeRF Blender format (data/README.md describes it).

    python data/blender.py data/nerf_synthetic/lego      # what a scene holds, or what is wrong with it

nerf_single.py reads every scene through load: read_split, then composited on the background
and downsampled, with the cameras scaled to match. Bad input is a DataError naming the file
and the frame.
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from data import DataError, layout, read_rgba, resize  # noqa: E402


def read_transforms(scene_dir, split):
    """transforms_<split>.json as a dict with a non-empty list of frames, and its path."""
    path = os.path.join(scene_dir, f"transforms_{split}.json")
    if not os.path.isfile(path):
        raise DataError(f"{path} not found: a Blender scene needs transforms_{{train,val,test}}.json")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise DataError(f"{path} is not valid JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DataError(f'{path} has no "frames" list: not a Blender-format transforms file')
    return meta, path


def frame_file(scene_dir, path, k, frame, key="file_path", ext=".png"):
    """The file a frame names, which must lie inside the scene directory (textually: a
    scene may hold symlinks, but no `..` may lead out of it)."""
    if not isinstance(frame, dict) or not isinstance(frame.get(key), str):
        raise DataError(f"{path}: frame {k} has no {key}")
    root = os.path.abspath(scene_dir)
    fname = os.path.abspath(os.path.join(root, frame[key]))
    if os.path.commonpath([root, fname]) != root:
        raise DataError(f"{path}: frame {k}'s {key} {frame[key]!r} points outside the scene directory")
    fname += "" if os.path.splitext(fname)[1] else ext
    if not os.path.isfile(fname):
        raise DataError(f"{fname} not found (frame {k} of {path})")
    return fname


def intrinsics(meta, path, width, height):
    """(fx, fy), (cx, cy) in pixels of width x height images: instant-ngp's fl_x, fl_y, cx,
    cy (with w, h) where present, else the Blender scenes' camera_angle_x, square pixels and
    the principal point at the centre."""
    try:
        w, h = float(meta.get("w", width)), float(meta.get("h", height))
        if "fl_x" in meta:
            fx = float(meta["fl_x"])
            fy = float(meta.get("fl_y", fx))
        elif "camera_angle_x" in meta:
            angle = float(meta["camera_angle_x"])
            if not 0 < angle < math.pi:
                hint = (
                    f" (in degrees? {angle:g} degrees is {math.radians(angle):.4f} radians)"
                    if math.pi <= angle < 180
                    else ""
                )
                raise DataError(f"{path}: camera_angle_x must be an angle in (0, pi) radians, got {angle:g}{hint}")
            fx = fy = 0.5 * width / math.tan(0.5 * angle)
        else:
            raise DataError(f"{path} has neither camera_angle_x nor fl_x: the focal length is unknown")
        cx, cy = float(meta.get("cx", width / 2)), float(meta.get("cy", height / 2))
    except (TypeError, ValueError) as e:
        raise DataError(f"{path}: the camera intrinsics are not numbers ({e})") from None
    if (w, h) != (width, height):
        raise DataError(f"{path} says the images are {w:g}x{h:g} (w x h) but they are {width}x{height}")
    if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy)):
        raise DataError(f"{path}: the focal length must be positive, got fx={fx} fy={fy}")
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise DataError(f"{path}: the principal point must be finite, got cx={cx} cy={cy}")
    return (fx, fy), (cx, cy)


def read_pose(path, k, frame, tol=1e-3):
    """A frame's camera-to-world matrix, checked: finite, a rotation (orthonormal within
    tol, determinant +1: not scaled, sheared or mirrored) and a bottom row [0, 0, 0, 1]."""
    pose = np.asarray(frame.get("transform_matrix"), dtype=object)
    if pose.shape != (4, 4):
        raise DataError(f"{path}: frame {k} has no 4x4 transform_matrix")
    try:
        pose = pose.astype(np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{path}: frame {k}'s transform_matrix is not numbers") from None
    R = pose[:3, :3]
    if not np.isfinite(pose).all():
        raise DataError(f"{path}: frame {k}'s transform_matrix holds NaN or inf")
    if np.abs(R.T @ R - np.eye(3)).max() > tol:
        raise DataError(
            f"{path}: frame {k}'s rotation is not orthonormal (scaled or sheared): R^T R is off "
            f"the identity by {np.abs(R.T @ R - np.eye(3)).max():.3g}"
        )
    if np.linalg.det(R) < 0:
        raise DataError(f"{path}: frame {k}'s rotation has determinant -1: a mirrored camera")
    if not np.array_equal(pose[3], [0, 0, 0, 1]):
        raise DataError(f"{path}: frame {k}'s transform_matrix has bottom row {pose[3].tolist()}, not [0, 0, 0, 1]")
    return pose.astype(np.float32)


def read_split(scene_dir, split, skip=1):
    """Every skip-th frame of transforms_<split>.json: RGBA images [N, H, W, 4] (straight
    alpha), camera-to-world poses [N, 4, 4] (OpenGL axes), the intrinsics and, where every
    frame names a depth_file_path (.npy z-depth), depths [N, H, W] (else None)."""
    meta, path = read_transforms(scene_dir, split)
    rgba, poses, depths = [], [], []
    frames = meta["frames"][::skip]
    with_depth = all(isinstance(fr, dict) and "depth_file_path" in fr for fr in frames)
    for k, frame in zip(range(0, len(frames) * skip, skip), frames):
        fname = frame_file(scene_dir, path, k, frame)
        img = read_rgba(fname)
        if rgba and img.shape != rgba[0].shape:
            raise DataError(
                f"{fname} is {img.shape[1]}x{img.shape[0]} but the split's first image is "
                f"{rgba[0].shape[1]}x{rgba[0].shape[0]}: all images of a split must be one size"
            )
        poses.append(read_pose(path, k, frame))
        rgba.append(img)
        if with_depth:
            dname = frame_file(scene_dir, path, k, frame, "depth_file_path", ".npy")
            try:
                depth = np.load(dname, allow_pickle=False)
            except Exception as e:
                raise DataError(f"{dname} cannot be read as a depth map ({type(e).__name__})") from None
            if depth.shape != img.shape[:2]:
                raise DataError(f"{dname} is {depth.shape} but its image {fname} is {img.shape[:2]}")
            depths.append(depth.astype(np.float32))
    focal, center = intrinsics(meta, path, rgba[0].shape[1], rgba[0].shape[0])
    return {
        "rgba": np.stack(rgba),
        "poses": np.stack(poses),
        "focal": focal,
        "center": center,
        "depths": np.stack(depths) if with_depth else None,
    }


def load(scene_dir, split, res, background, skip=1):
    """Every skip-th view of a split at width `res`, as torch tensors: straight alpha
    composited on the background (rgb*a + bg*(1-a)), then area-downsampled (compositing
    first is the premultiplied-correct order; a scene already at width `res` is left
    untouched, so a 400x400 copy is not halved again), and the intrinsics scaled with the
    image (the angle holds at any size). Depth is averaged where the surface covers the
    pixel, as rendering weighs it. Returns images [N, H, W, 3], alphas [N, H, W], poses
    [N, 4, 4], (height, width, (fx, fy), (cx, cy)) and depths [N, H, W] or None."""
    scene = read_split(scene_dir, split, skip)
    rgba = torch.from_numpy(scene["rgba"])
    a = rgba[..., 3:]
    x = torch.cat([rgba[..., :3] * a + background * (1.0 - a), a], -1)
    if scene["depths"] is not None:
        x = torch.cat([x, torch.from_numpy(scene["depths"])[..., None] * a], -1)
    try:
        x, camera = resize(x, (*rgba.shape[1:3], scene["focal"], scene["center"]), res)
    except DataError as e:
        raise DataError(f"{e} in {scene_dir}") from None
    alpha = x[..., 3].contiguous()
    depths = (x[..., 4] / alpha.clamp(min=1e-6) * (alpha > 0)).contiguous() if x.shape[-1] > 4 else None
    return x[..., :3].contiguous(), alpha, torch.from_numpy(scene["poses"]), camera, depths


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene_dir")
    args = p.parse_args(argv)
    try:
        layout(args.scene_dir)
        for split in ("train", "val", "test"):
            s = read_split(args.scene_dir, split)
            n, h, w = s["rgba"].shape[:3]
            print(
                f"{split}: {n} views of {w}x{h}, focal {s['focal'][0]:.2f} x {s['focal'][1]:.2f} px, "
                f"principal point ({s['center'][0]:g}, {s['center'][1]:g})"
                + (", with depth" if s["depths"] is not None else "")
            )
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
