"""Read and check a scene in the LLFF layout: NeRF's forward-facing scenes (fern, flower, ...) and
a user's own COLMAP captures converted by LLFF's imgs2poses.py.

    python data/llff.py ../shared/data/real/juicebox --factor 4   # what a scene holds, or what is wrong

The layout:

    scene/
      poses_bounds.npy   N rows of 17 float64: a 3x5 matrix, row-major, [R | t | (h, w, f)]: the
                         camera-to-world rotation in LLFF's axes (down, right, back), the camera
                         position, and the height, width and focal (pixels) of the originals;
                         then near and far: the depth range of the points the view sees
      images/            the originals (.jpg, .jpeg or .png, any case), one a row: the rows are
                         in the order of the names sorted as strings
      images_<N>/        the same images downscaled N times (optional, as LLFF's minify makes them)

The rotation's columns become OpenGL's camera axes (x right, y up, looking down -z) as NeRF's
load_llff_data turns them: [right, up, back] = [col1, -col0, col2].

The normalisation (normalise; load_llff_data with bd_factor=0.75 and recenter=True) is a
similarity of the world. First a scale s = 1 / (0.75 * the least near bound of all views)
multiplies the camera positions and the bounds, so that the nearest point any view sees lies at
depth 1/0.75; rotations are untouched. Then the scaled world is recentred on the average pose
c2w_avg: its origin is the mean camera position, its z axis the normalised sum of the cameras' z
(back) axes, its x axis normalise(u x z) with u the sum of the cameras' y axes, its y axis z x x;
poses = inv(c2w_avg) @ poses, so that the average camera sits at the origin looking down -z, and
a world point x maps to inv(c2w_avg) @ (s * x). Bounds are depths: recentring leaves them alone.

The splits (splits): test = every 8th view from view 0 (the paper's llffhold = 8), val = the
views 4 after them (i % 8 == 4), held out of training too; train = the rest.

`factor` N reads images_N/ (factor 1: images/). Where images_N/ is missing, the nearest larger
images (the largest M < N with images_M/, else images/) are area-averaged to round(h / N) x
round(w / N), h and w the originals' size in poses_bounds.npy. factor 0 reads the smallest
images there are. The focal is scaled to the loaded images (f * W / w across, f * H / h down)
and the principal point is their centre. Bad input is a DataError naming the file.
"""

import os
import re
import sys

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    import project_root  # noqa: F401
from data import DataError, composite, image_size, read_rgba, scene_parser, script, shrink  # noqa: E402

BD_FACTOR = 0.75
LLFF_HOLD = 8
IMAGE_EXTS = (".jpg", ".jpeg", ".png")
SPLITS = ("train", "val", "test", "train+val")  # train+val: every view but the test views


def _unit(v):
    return v / np.linalg.norm(v)


def _viewmatrix(z, up, pos):
    """Camera-to-world [4, 4] with back axis along z and up as near `up` as it can be: the
    original code's viewmatrix (x = up x z, y = z x x)."""
    z = _unit(z)
    x = _unit(np.cross(up, z))
    y = _unit(np.cross(z, x))
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, pos
    return m


def average_pose(poses):
    """The average of camera-to-world poses [N, 4, 4], as a pose [4, 4]: at the mean camera
    position, z along the normalised sum of the cameras' z axes, y nearest to their summed y."""
    poses = np.asarray(poses, dtype=np.float64)
    z, up = poses[:, :3, 2].sum(0), poses[:, :3, 1].sum(0)
    # cameras facing every way (a full turn) have no average direction: the recentring is undefined
    if np.linalg.norm(z) < 1e-6 * len(poses) or np.linalg.norm(np.cross(up, z)) < 1e-6 * len(poses) ** 2:
        raise DataError(f"the {len(poses)} cameras' viewing directions (or up axes) cancel out: no average pose")
    return _viewmatrix(z, up, poses[:, :3, 3].mean(0))


def normalise(poses, bounds, bd_factor=BD_FACTOR):
    """(poses, bounds, scale, c2w_avg) of OpenGL camera-to-world poses [N, 4, 4] and near/far
    bounds [N, 2] in any world: scaled by scale = 1 / (bounds.min() * bd_factor) (positions
    and bounds; bd_factor None: scale 1), then recentred, poses = inv(c2w_avg) @ poses with
    c2w_avg the average pose of the scaled cameras. float64; the inputs are not changed."""
    poses = np.array(poses, dtype=np.float64)
    bounds = np.array(bounds, dtype=np.float64)
    scale = 1.0 if bd_factor is None else float(1.0 / (bounds.min() * bd_factor))
    poses[:, :3, 3] *= scale
    bounds *= scale
    c2w_avg = average_pose(poses)
    # c2w_avg is rigid by construction: its inverse is written out rather than solved for
    inv = np.eye(4)
    inv[:3, :3] = c2w_avg[:3, :3].T
    inv[:3, 3] = -c2w_avg[:3, :3].T @ c2w_avg[:3, 3]
    return inv @ poses, bounds, scale, c2w_avg


def axes_centre(poses):
    """The point nearest to every optical axis of cameras [N, 4, 4] (least squares), and whether it is the only
    one: not where the axes are parallel and every point of a line is as near (then the least-norm one)."""
    d, o = poses[:, :3, 2], poses[:, :3, 3]
    A = np.eye(3) - d[:, :, None] * d[:, None, :]  # projects onto the plane across each axis
    centre, _, _, s = np.linalg.lstsq(A.mean(0), (A @ o[:, :, None]).mean(0)[:, 0], rcond=None)
    return centre, s[-1] > 1e-10 * s[0]  # a condition number under 1e10: the axes are not (all but) parallel


def spherify(poses, bounds):
    """(poses, bounds) of a capture whose cameras look around an object rather than one way, put in a
    box around it, as the original code's spherify_poses does (without its render path): the world
    moved so that the point nearest to every camera's optical axis (least squares) is the origin,
    turned so that z points from there to the cameras' mean position, and scaled so that the cameras
    lie at an RMS radius of 1 (the bounds, depths, scaled alike)."""
    poses, bounds = np.array(poses, dtype=np.float64), np.array(bounds, dtype=np.float64)
    centre, single = axes_centre(poses)
    with np.errstate(all="ignore"):  # cameras that coincide: no direction from the centre to them
        z = _unit((poses[:, :3, 3] - centre).mean(0))
    if not single or not np.isfinite(z).all():
        raise DataError(
            f"the {len(poses)} cameras' optical axes are parallel or the cameras coincide: there is no point they "
            f"look around to centre the capture on (a capture that faces one way: --scene_space ndc or auto)"
        )
    x = _unit(np.cross([0.1, 0.2, 0.3], z))
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = np.stack([x, np.cross(z, x), z], 1), centre
    inv = np.eye(4)
    inv[:3, :3], inv[:3, 3] = frame[:3, :3].T, -frame[:3, :3].T @ centre
    poses = inv @ poses
    scale = 1.0 / np.sqrt((poses[:, :3, 3] ** 2).sum(-1).mean())
    poses[:, :3, 3] *= scale
    return poses, bounds * scale


def splits(n):
    """{"train", "val", "test", "train+val": view indices} of n views: test i % 8 == 0, val i % 8 == 4,
    train the rest; train+val every view but the test views, what the paper (and the original code)
    trains on when it reports on test. Fewer than 8 views: test is view 0, val view 4 where n > 4
    (empty for n <= 4); n < 2 leaves nothing to train on, a DataError."""
    i = np.arange(n)
    test, val = i[i % LLFF_HOLD == 0], i[i % LLFF_HOLD == LLFF_HOLD // 2]
    train = i[(i % LLFF_HOLD != 0) & (i % LLFF_HOLD != LLFF_HOLD // 2)]
    if len(train) == 0:
        raise DataError(
            f"{n} view{'' if n == 1 else 's'} cannot be split: every 8th view from view 0 is held out "
            f"for testing, which leaves none to train on (at least 2 views are needed)"
        )
    return {"train": train, "val": val, "test": test, "train+val": np.sort(np.concatenate([train, val]))}


def spiral(poses, bounds, n_frames=120, rots=2, zrate=0.5):
    """Camera-to-world [n_frames, 4, 4] (float32) of the original code's render_path_spiral, for
    normalised poses [N, 4, 4] and bounds [N, 2]: the cameras circle the average pose over
    `rots` turns within the 90th percentile of |camera position| per axis (z at `zrate` times
    the turn rate), each looking at the point `focus` in front of the average pose, where
    1/focus = 0.25/close + 0.75/far with close = 0.9 * the least near, far = 5 * the greatest
    far bound: mostly the near depth, as the disparity weighs it."""
    poses = np.asarray(poses, dtype=np.float64)
    bounds = np.asarray(bounds, dtype=np.float64)
    c2w = average_pose(poses)
    up = _unit(poses[:, :3, 1].sum(0))
    close_depth, inf_depth = bounds.min() * 0.9, bounds.max() * 5.0
    focus = 1.0 / ((1.0 - 0.75) / close_depth + 0.75 / inf_depth)
    radii = np.append(np.percentile(np.abs(poses[:, :3, 3]), 90, axis=0), 1.0)
    target = c2w[:3, :4] @ np.array([0.0, 0.0, -focus, 1.0])
    frames = []
    for t in np.linspace(0.0, 2.0 * np.pi * rots, n_frames + 1)[:-1]:
        centre = c2w[:3, :4] @ (np.array([np.cos(t), -np.sin(t), -np.sin(t * zrate), 1.0]) * radii)
        frames.append(_viewmatrix(centre - target, up, centre))
    return np.array(frames, dtype=np.float32).reshape(n_frames, 4, 4)


def view_angles(poses):
    """Degrees between each camera's viewing direction (-z) and their mean direction: how far
    a capture is from forward-facing."""
    poses = np.asarray(poses, dtype=np.float64)
    mean = _unit(poses[:, :3, 2].sum(0))
    return np.degrees(np.arccos(np.clip(poses[:, :3, 2] @ mean, -1.0, 1.0)))


def read_poses_bounds(scene_dir):
    """poses_bounds.npy checked, as float64 [N, 17], and its path."""
    if not os.path.isdir(scene_dir):
        raise DataError(
            f"scene directory {scene_dir!r} not found: an LLFF scene holds poses_bounds.npy and "
            f"images/ (data/llff.py explains the layout)"
        )
    path = os.path.join(scene_dir, "poses_bounds.npy")
    if not os.path.isfile(path):
        raise DataError(f"{path} not found: an LLFF scene needs poses_bounds.npy (LLFF's imgs2poses.py writes it)")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:
        raise DataError(f"{path} cannot be read as a .npy array ({type(e).__name__}): is it truncated?") from None
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] != 17:
        raise DataError(f"{path} has shape {arr.shape}: expected N x 17 (a 3x5 [R | t | h,w,f] and near, far a view)")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise DataError(f"{path} holds {arr.dtype} values, not numbers")
    arr = arr.astype(np.float64)
    for k in np.flatnonzero(~np.isfinite(arr).all(1))[:1]:
        raise DataError(f"{path}: row {k} holds NaN or inf")
    m = arr[:, :15].reshape(-1, 3, 5)
    hwf, bounds = m[:, :, 4], arr[:, 15:]
    for k in np.flatnonzero((hwf <= 0).any(1))[:1]:
        raise DataError(f"{path}: row {k} has h, w, f = {hwf[k].tolist()}: image size and focal must be positive")
    # LLFF writes one camera for all views; views of several sizes or focals are another layout
    for k in np.flatnonzero(np.abs(hwf - hwf[0]).max(1) > 1e-6 * np.abs(hwf[0]).max())[:1]:
        raise DataError(
            f"{path}: row {k} has h, w, f = {hwf[k].tolist()} but row 0 {hwf[0].tolist()}: "
            f"the LLFF layout holds one camera for all views"
        )
    for k in np.flatnonzero((bounds <= 0).any(1))[:1]:
        raise DataError(f"{path}: row {k} has near, far = {bounds[k].tolist()}: the bounds must be positive")
    for k in np.flatnonzero(bounds[:, 1] <= bounds[:, 0])[:1]:
        raise DataError(f"{path}: row {k} has near, far = {bounds[k].tolist()}: far must exceed near")
    R = m[:, :, :3]
    err = np.abs(np.transpose(R, (0, 2, 1)) @ R - np.eye(3)).max((1, 2))
    for k in np.flatnonzero(err > 1e-3)[:1]:
        raise DataError(
            f"{path}: row {k}'s rotation is not orthonormal (scaled or sheared): R^T R is off the "
            f"identity by {err[k]:.3g}"
        )
    for k in np.flatnonzero(np.linalg.det(R) < 0)[:1]:
        raise DataError(f"{path}: row {k}'s rotation has determinant -1: a mirrored camera")
    return arr, path


def image_folders(scene_dir):
    """{factor: folder} of the image folders there are: images/ is factor 1, images_N/ factor N."""
    found = {}
    for name in sorted(os.listdir(scene_dir)):
        m = re.fullmatch(r"images_(\d+)", name)
        if m and int(m.group(1)) >= 1 and os.path.isdir(os.path.join(scene_dir, name)):
            found.setdefault(int(m.group(1)), os.path.join(scene_dir, name))
    if os.path.isdir(os.path.join(scene_dir, "images")):
        found[1] = os.path.join(scene_dir, "images")
    return found


def factor_for(scene_dir, width=0):
    """The factor of the smallest images there are that are at least `width` wide (0: the smallest of
    all): what read's factor 0 is, given the width the images will be downsampled to."""
    found, w = image_folders(scene_dir), read_poses_bounds(scene_dir)[0][0, 9]
    wide = [m for m in found if round(w / m) >= width]
    return max(wide or found) if found else 1


def source(scene_dir, factor=0):
    """(folder, its factor, the factor to reach) for read's `factor` (the module says which)."""
    if not isinstance(factor, (int, np.integer)) or factor < 0:
        raise ValueError(f"factor must be an integer >= 0, got {factor!r}")
    found = image_folders(scene_dir)
    if not found:
        raise DataError(
            f"{os.path.join(scene_dir, 'images')} not found (nor any images_N): an LLFF scene keeps its images there"
        )
    if factor == 0:
        factor = max(found)
    if factor in found:
        return found[factor], factor, factor
    larger = [m for m in found if m < factor]
    if not larger:
        want = os.path.join(scene_dir, "images" if factor == 1 else f"images_{factor}")
        there = ", ".join(os.path.basename(found[m]) + "/" for m in sorted(found))
        raise DataError(
            f"{want} not found, and no larger images to downscale to factor {factor}: there are only "
            f"{there} (images are never upsampled)"
        )
    return found[max(larger)], max(larger), factor


def image_names(folder, n, path):
    """The image files of a folder, sorted as strings (as LLFF writes the rows), n of them."""
    names = sorted(
        f for f in os.listdir(folder) if f.lower().endswith(IMAGE_EXTS) and os.path.isfile(os.path.join(folder, f))
    )
    if len(names) != n:
        raise DataError(
            f"{folder} holds {len(names)} images but {path} has {n} rows: one image a row, in the "
            f"order of their sorted names"
        )
    return names


def to_opengl(arr):
    """Camera-to-world [N, 4, 4] in OpenGL axes from poses_bounds rows [N, 17]."""
    m = arr[:, :15].reshape(-1, 3, 5)
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = m[:, :, 1], -m[:, :, 0], m[:, :, 2]
    poses[:, :3, 3] = m[:, :, 3]
    return poses


def cameras(scene_dir, factor=0, spherical=False):
    """The scene's cameras, normalised, from poses_bounds.npy and the listing of the image
    folder `factor` reads (no image is decoded): poses [N, 4, 4] and bounds [N, 2] (float64),
    hwf (h, w, f of the originals), names (that folder's, sorted), scale and c2w_avg (the
    similarity: a world point x is inv(c2w_avg) @ (scale * x) after it). spherical: then put in
    a box around what they look at (spherify), for cameras that do not all face one way."""
    arr, path = read_poses_bounds(scene_dir)
    folder = source(scene_dir, factor)[0]
    names = image_names(folder, len(arr), path)
    try:
        poses, bounds, scale, c2w_avg = normalise(to_opengl(arr), arr[:, 15:])
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    try:
        poses, bounds = spherify(poses, bounds) if spherical else (poses, bounds)
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    h, w, f = arr[0, 4:15:5]
    return {
        "poses": poses,
        "bounds": bounds,
        "hwf": (float(h), float(w), float(f)),
        "names": names,
        "scale": scale,
        "c2w_avg": c2w_avg,
    }


def image_sizes(folder, names):
    """(width, height) of every image from its header alone, checked to be one size: a folder of
    mixed sizes is a mix of captures or of downscalings, even where a split is all one size."""
    sizes = []
    for name in names:
        fname = os.path.join(folder, name)
        sizes.append(image_size(fname))
        if sizes[-1] != sizes[0]:
            raise DataError(
                f"{fname} is {sizes[-1][0]}x{sizes[-1][1]} but {os.path.join(folder, names[0])} is "
                f"{sizes[0][0]}x{sizes[0][1]}: all images of {folder} must be one size"
            )
    return sizes[0]


def read(scene_dir, split, skip=1, factor=0, spherical=False, res=0):
    """Every skip-th view of a split, each area-downsampled (data.shrink) to its factor's size and then
    to width res (0: the factor's) as it is read, so that a folder of full-size photographs is never
    held at full size: rgba float32 [N, H, W, 4] in [0, 1] (straight alpha: a capture with its
    background removed keeps it; photographs are opaque), poses float32 [N, 4, 4] (normalised, or
    in a box with spherical: cameras; OpenGL axes), intrinsics float64 [N, 4] (fx, fy, cx, cy in
    pixels of these images), bounds float32 [N, 2] (normalised) and names. Only the split's images
    are decoded."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not isinstance(skip, (int, np.integer)) or skip < 1:
        raise ValueError(f"skip must be an integer >= 1, got {skip!r}")
    cams = cameras(scene_dir, factor, spherical)
    folder, have, want = source(scene_dir, factor)
    path = os.path.join(scene_dir, "poses_bounds.npy")
    try:
        idx = splits(len(cams["names"]))[split][::skip]
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    if len(idx) == 0:
        raise DataError(
            f"{path}: the {split} split of {len(cams['names'])} views is empty (view 4 is the first val view)"
        )
    h, w, f = cams["hwf"]
    width, height = image_sizes(folder, cams["names"])
    # images that are not the originals' shape are rotated or cropped: the focal would not hold
    if abs(height - h * width / w) > 1.0:
        raise DataError(
            f"{folder}'s images are {width}x{height} but {path} says the originals are {w:g}x{h:g}: "
            f"not the same shape (rotated or cropped?)"
        )
    size = (round(h / want), round(w / want)) if want != have else (height, width)
    if size[0] > height or size[1] > width:
        raise DataError(
            f"{folder}'s images are {width}x{height}, smaller than factor {want} of the originals "
            f"({size[1]}x{size[0]}): no upsampling"
        )
    if res > size[1]:
        raise DataError(f"res={res} is larger than the images' width {size[1]}: no upsampling in {scene_dir}")
    out = (round(size[0] * res / size[1]), res) if res else size
    rgba = []
    for k in idx:
        fname = os.path.join(folder, cams["names"][k])
        img = read_rgba(fname)
        if img.shape[:2] != (height, width):
            raise DataError(f"{fname} decodes to {img.shape[1]}x{img.shape[0]} but its header says {width}x{height}")
        rgba.append(shrink(shrink(torch.from_numpy(img), *size), *out))
    H, W = out
    intrinsics = np.tile([f * W / w, f * H / h, W / 2, H / 2], (len(idx), 1)).astype(np.float64)
    return {
        "rgba": torch.stack(rgba).numpy(),
        "poses": cams["poses"][idx].astype(np.float32),
        "intrinsics": intrinsics,
        "bounds": cams["bounds"][idx].astype(np.float32),
        "names": [cams["names"][k] for k in idx],
    }


def load(scene_dir, split, res=0, skip=1, factor=0, spherical=False, background=0.0):
    """read's views at width res (0: as read) as torch tensors, in the form every reader's load gives
    (data/__init__.py): straight alpha composited on the background, as a Blender scene's is (ones for
    photographs), no distortion, no depths; and the scene's NDC projection scale (2 f / w, 2 f / h)."""
    scene = read(scene_dir, split, skip, factor, spherical, res)
    x = composite(torch.from_numpy(scene["rgba"]), background)
    h, w, f = cameras(scene_dir, factor)["hwf"]
    ndc = (2 * f / w, 2 * f / h)  # the scene's NDC projection: every view shares the originals' camera
    return (
        x[..., :3].contiguous(),
        x[..., 3].contiguous(),
        torch.from_numpy(scene["poses"]),
        (*x.shape[1:3], torch.from_numpy(scene["intrinsics"]), None, ndc),
        None,
    )


@script
def main(argv=None):
    p = scene_parser(__doc__)
    p.add_argument("--factor", type=int, default=0, help="read images_N (0: the smallest images there are)")
    args = p.parse_args(argv)
    if args.factor < 0:
        p.error(f"--factor must be >= 0, got {args.factor}")
    cams = cameras(args.scene_dir, args.factor)
    folder, have, want = source(args.scene_dir, args.factor)
    h, w, f = cams["hwf"]
    print(
        f"{len(cams['names'])} views, originals {w:g}x{h:g} with focal {f:.2f} px; reading "
        f"{os.path.basename(folder)}/" + (f" downscaled to factor {want}" if want != have else "")
    )
    for split in SPLITS[:3]:
        if split == "val" and len(splits(len(cams["names"]))["val"]) == 0:
            print("val: no views (fewer than 5)")
            continue
        s = read(args.scene_dir, split, factor=args.factor)
        n, H, W = s["rgba"].shape[:3]
        fx, fy, cx, cy = s["intrinsics"][0]
        print(f"{split}: {n} views of {W}x{H}, focal {fx:.2f} x {fy:.2f} px, principal point ({cx:g}, {cy:g})")
    b, sc = cams["bounds"], cams["scale"]
    print(
        f"bounds: near {b[:, 0].min() / sc:.4g}..{b[:, 0].max() / sc:.4g}, far {b[:, 1].min() / sc:.4g}.."
        f"{b[:, 1].max() / sc:.4g} as written; {b.min():.4g}..{b.max():.4g} normalised (scale {sc:.4g})"
    )
    a = view_angles(cams["poses"])
    print(f"view directions: within {a.max():.1f} degrees of their mean (median {np.median(a):.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
