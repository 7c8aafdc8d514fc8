"""Read and check a scene in the NeRF Blender format (data/README.md describes it), or a capture
in nerfstudio's or instant-ngp's single transforms.json.

    python data/blender.py data/nerf_synthetic/lego      # what a scene holds, or what is wrong with it

nerf_single.py reads every scene through load: read_split, each frame downsampled as it is read
with its camera scaled to match, then composited on the background. Bad input is a DataError
naming the file and the frame.

A file_path is relative to the scene's folder, or absolute; one without an extension is tried as
.png, .jpg and .jpeg, then .PNG, .JPG and .JPEG, in that order. The cameras
(`lens`), from a transforms file's top level or from a frame (a frame's own values win):
  fl_x, fl_y      focal lengths in pixels (one alone serves both); without either, camera_angle_x
                  and camera_angle_y (the full angles across and down, in radians) give them
                  (a frame with any of the four has its own focal length)
  cx, cy, w, h    the principal point (default: the centre) and the size of the images they are
                  given for: images of another size of the same shape are a smaller (or larger)
                  copy, and the intrinsics are scaled to them; another shape is refused. Frames
                  of several sizes of one shape are read at the narrowest one's width
  k1 k2 k3 p1 p2  OpenCV's radial-tangential distortion (data/lens.py), missing terms 0
  is_fisheye      true: the equidistant fisheye (data/lens.py) with k1 k2 k3 k4, as instant-ngp's
                  colmap2nerf.py writes COLMAP's fisheyes (p1 p2 then 0); a camera_model beside it
                  must agree
  camera_model    the terms a lens may have: OPENCV (or none given) k1 k2 k3 p1 p2, PINHOLE and
                  SIMPLE_PINHOLE none, SIMPLE_RADIAL k1, RADIAL k1 and k2, OPENCV_FISHEYE (or
                  none given, with is_fisheye) the fisheye's k1 k2 k3 k4; the SIMPLE_ models and
                  RADIAL have one focal length. Other models (EQUIRECTANGULAR) are refused:
                  undistort the images to a PINHOLE camera first.
A lens that folds the image or that data/lens.py does not undo everywhere on it, and a fisheye that
sees 90 degrees from its axis or more, are refused (colmap.check_lens), as is a split of fisheyes
beside other cameras.

A folder holding transforms.json and no transforms_<split>.json is a capture (is_capture), as
nerfstudio's ns-process-data and instant-ngp's colmap2nerf.py write one: a single file without
splits. Its frames, sorted by file_path (as instant-ngp sorts them), are held out as data/llff.py
holds out an LLFF capture's views (llff.splits: test every 8th from frame 0, val the 4th after
each, train the rest). Both tools write camera-to-world matrices in the original NeRF code's
convention, OpenGL's camera axes (x right, y up, looking down -z), as the Blender scenes have
(instant-ngp turns them into its own axes, the y and z columns negated and the rows cycled, when
it loads them, not in the file): they are read alike. A capture is not a synthetic scene centred
in a known box, so it is normalised as llff.spherify normalises a capture that looks around an
object: the point nearest every optical axis moved to the origin, the cameras at an RMS radius
of 1 (spherify_capture). It has no NDC projection: NDC needs the depth range of what the views
see (an LLFF or COLMAP capture's bounds), which transforms.json does not hold. A capture's
depth_file_path is not read: nerfstudio's depth maps are 16-bit images in the sensor's units,
not the .npy z-depth of the Blender layout.

instant-ngp's scale, offset and aabb_scale (by default 0.33, [0.5, 0.5, 0.5] and 1) map the
camera positions into its unit cube (p' = p * scale + offset) and set the box it marches rays
through (aabb_scale times that cube, about its centre). They are read and checked (numbers) but
not applied: this program normalises a capture itself and chooses its own box, and spherify
undoes any scale and offset applied before it.
"""

import json
import math
import os
import sys

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    import project_root  # noqa: F401
from data import DataError, colmap, composite, image_size, layout, llff, read_rgba, scaled, scene_parser, script, shrink  # noqa: E402
from data.lens import FISHEYE, RADTAN, bends, is_fisheye  # noqa: E402

SPLITS = ("train", "val", "test")
CAPTURE = "transforms.json"
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
LENS_TERMS = ("k1", "k2", "k3", "k4", "p1", "p2")  # every term a lens may name
FOCAL_KEYS = ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y")
# camera_model: (the distortion terms it has, whether it has one focal length)
CAMERA_MODELS = {
    "OPENCV": (RADTAN, False),
    "PINHOLE": ((), False),
    "SIMPLE_PINHOLE": ((), True),
    "SIMPLE_RADIAL": (("k1",), True),
    "RADIAL": (("k1", "k2"), True),
    "OPENCV_FISHEYE": (FISHEYE, False),
}


def is_capture(scene_dir):
    """Whether scene_dir holds a capture in one transforms.json (nerfstudio, instant-ngp) rather than
    a Blender scene's transforms_<split>.json."""
    return os.path.isfile(os.path.join(scene_dir, CAPTURE)) and not any(
        os.path.isfile(os.path.join(scene_dir, f"transforms_{split}.json")) for split in SPLITS
    )


def read_json(path):
    """A transforms file as a dict with a non-empty list of frames."""
    try:
        with open(path) as f:
            meta = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise DataError(f"{path} is not valid JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DataError(f'{path} has no "frames" list: not a Blender-format transforms file')
    return meta


def read_transforms(scene_dir, split):
    """transforms_<split>.json as a dict with a non-empty list of frames, and its path."""
    path = os.path.join(scene_dir, f"transforms_{split}.json")
    if not os.path.isfile(path):
        raise DataError(f"{path} not found: a Blender scene needs transforms_{{train,val,test}}.json")
    return read_json(path), path


def frame_file(scene_dir, path, k, frame, key="file_path", exts=IMAGE_EXTS):
    """The file a frame names: relative to the scene directory, or absolute (nerfstudio and instant-ngp
    read both, and `..` in them); a name without an extension is the first of it + each of exts, then
    each in upper case (a camera's IMG_0001.JPG), that exists."""
    if not isinstance(frame, dict) or not isinstance(frame.get(key), str):
        raise DataError(f"{path}: frame {k} has no {key}")
    fname = os.path.join(scene_dir, frame[key])  # an absolute file_path is itself
    tried = exts + tuple(ext.upper() for ext in exts)
    names = [fname] if os.path.splitext(fname)[1] else [fname + ext for ext in tried]
    for name in names:
        if os.path.isfile(name):
            return name
    others = f" (nor {', '.join(tried[1:])})" if len(names) > 1 else ""
    raise DataError(f"{names[0]} not found{others} (frame {k} of {path})")


def number(value, where, key):
    """A JSON number as a float (NaN and inf pass, for the caller to judge); anything else is an
    error naming where it is."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(f"{where}: {key} is {json.dumps(value)}, not a number")
    return float(value)


def focal_from_angle(angle, size, where, key):
    """The focal length in pixels of a full field-of-view angle (radians) across `size` pixels."""
    if not 0 < angle < math.pi:
        hint = (
            f" (in degrees? {angle:g} degrees is {math.radians(angle):.4f} radians)" if math.pi <= angle < 180 else ""
        )
        raise DataError(f"{where}: {key} must be an angle in (0, pi) radians, got {angle:g}{hint}")
    return 0.5 * size / math.tan(0.5 * angle)


def lens(meta, frame, path, k, width, height):
    """Frame k's camera for its width x height image, from the keys the module lists (a frame's
    own values before the file's top level): (fx, fy, cx, cy) in pixels, its lens (data/lens.py: (k1, k2,
    p1, p2, k3), or a fisheye's (k1, k2, k3, k4)), checked, and its camera model (OPENCV or
    OPENCV_FISHEYE where not given). That the lens does not fold the image is the caller's to check
    (colmap.check_lens), once a lens."""

    def at(*keys):  # where the value of keys is written
        return f"{path}: frame {k}" if any(key in frame for key in keys) else path

    def get(key, default=None):
        return number(frame.get(key, meta.get(key, default)), at(key), key)

    src = frame if any(key in frame for key in FOCAL_KEYS) else meta
    where = at(*FOCAL_KEYS)
    f = {}
    for axis, size in (("x", width), ("y", height)):
        if f"fl_{axis}" in src:
            f[axis] = number(src[f"fl_{axis}"], where, f"fl_{axis}")
        elif f"camera_angle_{axis}" in src:
            angle = number(src[f"camera_angle_{axis}"], where, f"camera_angle_{axis}")
            f[axis] = focal_from_angle(angle, size, where, f"camera_angle_{axis}")
    if not f:
        raise DataError(f"{path} has neither camera_angle_x nor fl_x: the focal length is unknown")
    fx, fy = f.get("x", f.get("y")), f.get("y", f.get("x"))
    if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy)):
        raise DataError(f"{where}: the focal length must be positive, got fx={fx} fy={fy}")
    w, h = get("w", width), get("h", height)
    if (w, h) != (width, height):
        raise DataError(f"{at('w', 'h')} says the images are {w:g}x{h:g} (w x h) but they are {width}x{height}")
    cx, cy = get("cx", width / 2), get("cy", height / 2)
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise DataError(f"{at('cx', 'cy')}: the principal point must be finite, got cx={cx} cy={cy}")
    model = frame.get("camera_model", meta.get("camera_model"))
    if model is not None and (not isinstance(model, str) or model not in CAMERA_MODELS):
        raise DataError(
            f"{at('camera_model')}: camera_model {json.dumps(model)} is not supported (supported: "
            f"{', '.join(CAMERA_MODELS)}): undistort the images to a PINHOLE camera first"
        )
    fisheye = frame.get("is_fisheye", meta.get("is_fisheye"))
    if fisheye is not None and not isinstance(fisheye, bool):
        raise DataError(f"{at('is_fisheye')}: is_fisheye is {json.dumps(fisheye)}, not true or false")
    if fisheye is not None and model is not None and fisheye != (model == "OPENCV_FISHEYE"):
        raise DataError(
            f"{at('is_fisheye', 'camera_model')}: is_fisheye is {json.dumps(fisheye)}, but camera_model is {model}"
        )
    model = model or ("OPENCV_FISHEYE" if fisheye else "OPENCV")
    terms, one_focal = CAMERA_MODELS[model]
    for term in LENS_TERMS:
        v = get(term, 0.0)
        if not math.isfinite(v):
            raise DataError(f"{at(term)}: the distortion {term} must be finite, got {v}")
        if v and term not in terms:
            hint = "; a fisheye's needs is_fisheye or camera_model OPENCV_FISHEYE" if term == "k4" else ""
            raise DataError(
                f"{at(term)}: {term}={v:g}, but a {model} camera has no {term} (its distortion: "
                f"{', '.join(terms) or 'none'}{hint})"
            )
    dist = tuple(get(term, 0.0) for term in (FISHEYE if model == "OPENCV_FISHEYE" else RADTAN))
    if one_focal and fx != fy:
        raise DataError(f"{where}: a {model} camera has one focal length, but fx={fx:g} and fy={fy:g}")
    return (fx, fy, cx, cy), dist, model


def stated_size(meta, frame, path, k, fname, width, height):
    """The w x h a frame's camera is given for (a frame's own w, h before the file's; default: its image's
    width x height). A smaller copy of the images keeps their shape: the intrinsics are scaled to it by
    the caller; any other shape is a DataError."""
    where = f"{path}: frame {k}" if "w" in frame or "h" in frame else path
    w, h = (number(frame.get(key, meta.get(key, size)), where, key) for key, size in (("w", width), ("h", height)))
    if not (w > 0 and h > 0 and math.isfinite(w * h)) or abs(h * width / w - height) > 1.0:
        raise DataError(
            f"{where} says the images are {w:g}x{h:g} (w x h) but {fname} is {width}x{height}: not the same shape "
            f"(rotated or cropped?)"
        )
    return w, h


def read_pose(path, k, frame, tol=1e-3):
    """A frame's camera-to-world matrix (float64), checked: finite, a rotation (orthonormal within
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
    return pose


def ngp_box(meta, path):
    """instant-ngp's scale, offset and aabb_scale where the file gives them, checked (the module
    says why they are not applied): {key: float, offset: 3 floats (one number serves all three)}."""
    box = {}
    for key in ("scale", "aabb_scale"):
        if key in meta:
            box[key] = number(meta[key], path, key)
            if not (box[key] > 0 and math.isfinite(box[key])):
                raise DataError(f"{path}: {key} must be a positive number, got {box[key]:g}")
    if "offset" in meta:
        offset = meta["offset"] if isinstance(meta["offset"], list) else [meta["offset"]] * 3
        if len(offset) != 3:
            raise DataError(f"{path}: offset is {json.dumps(meta['offset'])}: one number or three")
        box["offset"] = tuple(number(v, path, "offset") for v in offset)
        if not all(map(math.isfinite, box["offset"])):
            raise DataError(f"{path}: offset {list(box['offset'])} is not finite")
    return box


def spherify_capture(poses, path):
    """A capture's camera-to-world poses [N, 4, 4] (float64) put in a box around what they look
    at, as llff.spherify puts an LLFF capture (which also scales its depth bounds: a capture in
    transforms.json has none, so ones stand in for them)."""
    try:
        return llff.spherify(poses, np.ones((len(poses), 2)))[0]
    except DataError as e:
        raise DataError(f"{path}: {e}") from None


def capture_poses(scene_dir):
    """A capture's transforms.json: every frame's camera-to-world pose, in file_path order, normalised by
    spherify_capture as read_split normalises them; no image is read."""
    path = os.path.join(scene_dir, CAPTURE)
    frames = read_json(path)["frames"]
    for k, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise DataError(f"{path}: frame {k} has no file_path")
    order = sorted(range(len(frames)), key=lambda k: frames[k]["file_path"])
    return spherify_capture(np.stack([read_pose(path, k, frames[k]) for k in order]), path), order


def frame_sizes(scene_dir, path, frames, keys):
    """The files of frames[k] for k in keys, and their images' (width, height) from the headers alone:
    dicts by k."""
    files = {k: frame_file(scene_dir, path, k, frames[k]) for k in keys}
    return files, {k: image_size(f) for k, f in files.items()}


def read_split(scene_dir, split, skip=1, res=None):
    """Every skip-th frame of a split: of transforms_<split>.json, or of a capture's transforms.json
    (is_capture; the module says how its frames are split), each area-downsampled to width `res` as it
    is read (data.shrink; None: the narrowest frame's width, 0: load's default; frames of several sizes
    must have one shape, their heights at that width within a pixel). Returns rgba [N, H, W, 4]
    (straight alpha), poses float32 [N, 4, 4] (OpenGL camera-to-world; a capture's normalised by
    spherify_capture over all its frames), intrinsics float64 [N, 4] (fx, fy, cx, cy in pixels of
    these images; a w and h that differ from the files' are a smaller copy's, scaled to them),
    dist float64 [N, 5] or, fisheyes, [N, 4] (lens), depths [N, H, W] where every frame of a Blender
    scene's split names a depth_file_path (.npy z-depth; downsampled weighed by alpha), else None;
    capture (bool), and ngp: instant-ngp's scale, offset and aabb_scale as the file gives them
    (ngp_box; not applied)."""
    capture = is_capture(scene_dir)
    if split not in (llff.SPLITS if capture else SPLITS):
        raise ValueError(f"split must be one of {llff.SPLITS if capture else SPLITS}, got {split!r}")
    if capture:
        path = os.path.join(scene_dir, CAPTURE)
        meta = read_json(path)
        frames = meta["frames"]
        all_poses, order = capture_poses(scene_dir)
        for a, b in zip(order, order[1:]):
            if frames[a]["file_path"] == frames[b]["file_path"]:
                raise DataError(f"{path}: frames {min(a, b)} and {max(a, b)} both name {frames[a]['file_path']!r}")
        try:
            picked = llff.splits(len(order))[split][::skip]
        except DataError as e:
            raise DataError(f"{path}: {e}") from None
        if len(picked) == 0:
            raise DataError(
                f"{path}: the {split} split of {len(order)} frames is empty (frame 4 is the first val frame)"
            )
        poses = all_poses[picked]
        ids = [order[i] for i in picked]
    else:
        meta, path = read_transforms(scene_dir, split)
        frames = meta["frames"]
        ids, poses = range(0, len(frames), skip), []
    box = ngp_box(meta, path)
    # one size for every view: the narrowest frame's width (of all a capture's frames, so that its
    # splits agree, as a COLMAP capture's do), the others of the same shape averaged down to it
    sized = order if capture else ids
    files, sizes = frame_sizes(scene_dir, path, frames, sized)
    narrow = min(sized, key=lambda k: sizes[k][0])
    w0 = sizes[narrow][0]
    width = w0 if res is None else res or (w0 if capture else min(HALF_RES, w0))
    if width > w0:
        raise DataError(f"res={width} is larger than {files[narrow]}'s width {w0}: no upsampling in {scene_dir}")
    tall = {k: h * width / w for k, (w, h) in sizes.items()}  # every frame's height at that width
    lo, hi = min(tall, key=tall.get), max(tall, key=tall.get)
    if tall[hi] - tall[lo] > 1.0:
        whole = "capture" if capture else "split"
        raise DataError(
            f"{files[lo]} is {sizes[lo][0]}x{sizes[lo][1]} but {files[hi]} is {sizes[hi][0]}x{sizes[hi][1]}: "
            f"frames of different aspect ratios are not supported: one aspect ratio per {whole}"
        )
    height = round(tall[narrow])
    rgba, intrinsics, dist, models, depths, checked = [], [], [], [], [], set()
    with_depth = not capture and all(isinstance(frames[k], dict) and "depth_file_path" in frames[k] for k in ids)
    for k in ids:
        fname = files[k]
        img = read_rgba(fname)
        h, w = img.shape[:2]
        if not capture:
            poses.append(read_pose(path, k, frames[k]))
        sw, sh = stated_size(meta, frames[k], path, k, fname, w, h)
        pinhole, d, model = lens(meta, frames[k], path, k, sw, sh)
        pinhole = scaled(pinhole, sw, sh, w, h)  # the file's camera, for a smaller copy of its images
        if (pinhole, d) not in checked:  # most frames share a lens: check it once
            colmap.check_lens(pinhole, w, h, d, f"{path}: frame {k}", "its camera", model)
            checked.add((pinhole, d))
        if dist and len(d) != len(dist[0]):
            raise DataError(
                f"{path}: frame {k}'s camera is {model}, but frame {ids[0]}'s is {models[0]}: a split's frames "
                f"are all fisheyes or none"
            )
        models.append(model)
        x = torch.from_numpy(img)
        if with_depth:
            dname = frame_file(scene_dir, path, k, frames[k], "depth_file_path", (".npy",))
            try:
                depth = np.load(dname, allow_pickle=False)
            except Exception as e:
                raise DataError(f"{dname} cannot be read as a depth map ({type(e).__name__})") from None
            if depth.shape != (h, w):
                raise DataError(f"{dname} is {depth.shape} but its image {fname} is {(h, w)}")
            x = torch.cat([x, torch.from_numpy(depth.astype(np.float32))[..., None]], -1)
        x = shrink(x, height, width)  # each frame as it is read: a capture's full-size photographs never pile up
        rgba.append(x[..., :4])
        depths.append(x[..., 4:])
        intrinsics.append(scaled(pinhole, w, h, width, height))
        dist.append(d)
    return {
        "rgba": torch.stack(rgba).numpy(),
        "poses": np.stack(poses).astype(np.float32),
        "intrinsics": np.array(intrinsics, np.float64),
        "dist": np.array(dist, np.float64),
        "depths": torch.stack(depths)[..., 0].numpy() if with_depth else None,
        "capture": capture,
        "ngp": box,
    }


HALF_RES = 400  # res 0 reads the scenes at half the originals' 800, as the original code's half_res does


def pose_spherical(theta, phi, radius):
    """Camera-to-world on a sphere of `radius` facing the origin; azimuth, elevation in degrees; z up."""
    (ct, st), (cp, sp) = ((math.cos(math.radians(a)), math.sin(math.radians(a))) for a in (theta, phi))
    trans = torch.tensor([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, radius], [0, 0, 0, 1]], dtype=torch.float32)
    rot_phi = torch.tensor([[1, 0, 0, 0], [0, cp, -sp, 0], [0, sp, cp, 0], [0, 0, 0, 1]], dtype=torch.float32)
    rot_theta = torch.tensor([[ct, 0, -st, 0], [0, 1, 0, 0], [st, 0, ct, 0], [0, 0, 0, 1]], dtype=torch.float32)
    blender_axes = torch.tensor([[-1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=torch.float32)
    return blender_axes @ rot_theta @ rot_phi @ trans


def load(scene_dir, split, res, background, skip=1):
    """Every skip-th view of a split (read_split) at width `res`, as torch tensors: area-downsampled
    as read (a scene already at width `res` is left untouched, so a 400x400 copy is not halved
    again), with the intrinsics scaled with the image (the angle holds at any size), then straight
    alpha composited on the background (rgb*a + bg*(1-a); read_split averages colour weighed by
    alpha, which is compositing first: the premultiplied-correct order). Depth is averaged where the
    surface covers the pixel, as rendering weighs it, and 0 where nothing does. Returns images
    [N, H, W, 3], alphas [N, H, W], poses [N, 4, 4], cameras (height, width, intrinsics [N, 4], dist
    [N, 5] or [N, 4], or None where the views are pinholes (bends), no NDC) and depths [N, H, W] or None. res 0 reads a
    Blender scene at HALF_RES wide, or the images' width where they are narrower, and a capture at
    its images' width."""
    scene = read_split(scene_dir, split, skip, res)
    x = composite(torch.from_numpy(scene["rgba"]), background)
    alpha = x[..., 3].contiguous()
    depths = None if scene["depths"] is None else torch.from_numpy(scene["depths"]) * (alpha > 0)
    dist = torch.from_numpy(scene["dist"]) if bends(scene["dist"]) else None
    cameras = (x.shape[1], x.shape[2], torch.from_numpy(scene["intrinsics"]), dist, None)
    return x[..., :3].contiguous(), alpha, torch.from_numpy(scene["poses"]), cameras, depths


@script
def main(argv=None):
    args = scene_parser(__doc__).parse_args(argv)
    capture = is_capture(args.scene_dir)
    if capture:
        n_frames = len(read_json(os.path.join(args.scene_dir, CAPTURE))["frames"])
        print(f"a capture: {n_frames} frames in {CAPTURE}, split as an LLFF capture, in a box (spherify)")
    else:
        layout(args.scene_dir)
    for split in SPLITS:
        if capture and split == "val" and n_frames <= 4:
            print("val: no views (fewer than 5 frames)")
            continue
        s = read_split(args.scene_dir, split)
        n, h, w = s["rgba"].shape[:3]
        fx, fy, cx, cy = s["intrinsics"][0]
        print(
            f"{split}: {n} views of {w}x{h}, focal {fx:.2f} x {fy:.2f} px, principal point ({cx:g}, {cy:g})"
            + ("" if (s["intrinsics"] == s["intrinsics"][0]).all() else " (the first view's; they differ)")
            + (", fisheye" if is_fisheye(s["dist"]) else ", distorted" if s["dist"].any() else "")
            + (", with depth" if s["depths"] is not None else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
