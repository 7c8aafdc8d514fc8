"""Any scene, whatever its layout: the settings its cameras decide, its views and its cameras, each
through its layout's reader (data/README.md), the video paths its cameras give and how its depth is drawn:

    synthetic    Blender transforms_<split>.json: rendered on transparency, cameras around the object
    llff         poses_bounds.npy (data/llff.py): a capture with each view's depth bounds
    colmap       sparse/<n>/ or sparse/ (data/colmap.py): a capture, bounds from the points each view sees
    nerfstudio   one transforms.json (data/blender.py): a capture without depth bounds

The settings a scene decides (settings), where the user leaves them to it:

  - synthetic scenes: the box [-1.5, 1.5]^3 of the Blender scenes, t in [2, 6], every 8th held-out
    view (their test split has 200), composited on the background.
  - captures keep their own background (no white; images with alpha, their background removed, are
    composited on black), and hold out 1 view in 8 for test and 1 for val;
    a run that reports on test trains on the rest and the val views (train_split: the paper's
    protocol), one that chooses on val on the rest alone. A capture faces forward when every view
    direction lies within FORWARD_ANGLE of their mean; with depth bounds (llff, colmap) it then takes
    NDC (Appendix C): t' in [0, 1] and the grid over the NDC box that holds every training ray
    (nerf_single.ndc_reach; the mean camera's cube [-1, 1]^3 here, widened where views turned from it
    see beyond). Any other capture is centred on what its cameras look at: the reader's spherify puts
    the point nearest every optical axis at the origin and the cameras at an RMS radius of 1. Where
    everything each view sees between its depth bounds lies in the box +-CAPTURE_BOX (in_box), the
    box, from 0.9 of the nearest bound to the farthest. Otherwise (farther bounds, or none: a
    photograph always has a background) all of space, contracted (nerf_single.contract) beyond radius
    1, the cameras' RMS distance: the ball holds the object and the cameras, the shell the world
    behind them, and the grid covers the contracted cube +-2; t runs from 0.9 of the nearest bound
    (NEAR without bounds) to the farthest (FAR without).

A video's path (camera_path) comes from the scene's own cameras: the spiral for a forward-facing
capture, an orbit at their centre, up, height and radius where they go around (circle), an arc
across the azimuths they cover where they do not; `render --path` chooses.
"""

import collections
import dataclasses
import math
import os

import numpy as np
import torch

from data import DataError, blender, colmap, layout, llff
from data.builtin import prepare as builtin

# the cameras of a split's views: their image size; per view (fx, fy) [N, 2] and (cx, cy) [N, 2] in pixels and the lens
# (data/lens.py: (k1, k2, p1, p2, k3) [N, 5], a fisheye's (k1, k2, k3, k4) [N, 4]) or None; and a capture's NDC
# projection scale (2 fx / W, 2 fy / H) or None. One view's Camera (view_camera) holds that view's [2], [2] and lens.
Camera = collections.namedtuple("Camera", "height width focal center dist ndc", defaults=(None, None))

# one split of a scene: images [N, H, W, 3] composited on the background, alphas [N, H, W], camera-to-world
# poses [N, 4, 4] (OpenGL axes: the camera looks down -z), the Camera, and z-depths [N, H, W] (0 where alpha is) or None
Views = collections.namedtuple("Views", "images alphas poses camera depths", defaults=(None,))

FORWARD_ANGLE = 30.0  # degrees: a capture faces forward when every view direction is within this of their mean ...
NDC_REACH = 2.5  # ... and every view's rays reach within this of the mean camera's cube at infinity (ndc_spread)
CAPTURE_BOX = 2.0  # the box around a capture's object: its cameras at radius 1, and the surroundings nearest them
NEAR, FAR = 0.05, 1000.0  # where samples start and end in a capture without depth bounds (cameras at radius 1)


BUILTIN = {"builtin": "blender", "builtin-forward": "forward", "builtin-colmap": "colmap", "builtin-around": "around",
           "builtin-around-fisheye": "around-fisheye", "builtin-around-pinhole": "around-pinhole"}  # fmt: skip


def folder(scene_dir, res=0, data_dir="data"):
    """scene_dir, or the folder of the built-in scene it names (BUILTIN) at width res (0: 100), written
    under data_dir on first use."""
    return builtin.prepare(res or 100, data_dir, BUILTIN[scene_dir]) if scene_dir in BUILTIN else scene_dir


def kind(scene_dir):
    """synthetic, llff, colmap or nerfstudio (the module says which)."""
    found = layout(scene_dir)
    return (
        "nerfstudio"
        if found == "blender" and blender.is_capture(scene_dir)
        else {"blender": "synthetic"}.get(found, found)
    )


def cameras(scene_dir, factor=0, spherical=False):
    """A capture's camera-to-world poses [N, 4, 4] and depth bounds [N, 2] (None without them) as its
    reader normalises them, or (None, None) for a synthetic scene."""
    return views_of(scene_dir, factor, spherical)[:2]


def widest(scene_dir, factor=0):
    """The widest a scene's views can be read (images are never upsampled): an LLFF capture's largest images
    (images_<factor>/'s, downscaled, where factor is given), a COLMAP capture's narrowest camera, a transforms
    file's narrowest frame (of a Blender scene's training split; the readers read frames of several sizes at
    the narrowest's width)."""
    scene = kind(scene_dir)
    if scene == "llff":
        folder, have, want = llff.source(scene_dir, factor or min(llff.image_folders(scene_dir), default=1))
        width = llff.image_sizes(folder, llff.cameras(scene_dir, have)["names"][:1])[0]
        return round(width * have / want)
    if scene == "colmap":  # the cameras its images use, from the model's cameras and images alone (no points)
        cam_path, img_path, _ = colmap.model_files(colmap.find_model(scene_dir))
        cams, used = colmap.read_cameras(cam_path), {im["camera_id"] for im in colmap.read_images(img_path).values()}
        return min((int(cam["width"]) for cid, cam in cams.items() if cid in used), default=0)
    meta, transforms = (
        (blender.read_json(os.path.join(scene_dir, blender.CAPTURE)), os.path.join(scene_dir, blender.CAPTURE))
        if scene == "nerfstudio"
        else blender.read_transforms(scene_dir, "train")
    )
    frames = range(len(meta["frames"]))
    return min(w for w, _ in blender.frame_sizes(scene_dir, transforms, meta["frames"], frames)[1].values())


def views_of(scene_dir, factor=0, spherical=False):
    """cameras' poses and bounds, and how far each view sees sideways: tan [N, 2], its image's half-width and
    half-height at depth 1 (from the principal point to the farther edge, the pinhole's) or None."""
    scene = kind(scene_dir)
    if scene == "llff":
        found = llff.cameras(scene_dir, factor, spherical)
        h, w, f = found["hwf"]
        tan = np.tile([w / 2 / f, h / 2 / f], (len(found["poses"]), 1))
    elif scene == "colmap":
        found = colmap.cameras(scene_dir, spherical)
        (fx, fy, cx, cy), (h, w) = found["intrinsics"].T, found["sizes"].T
        tan = np.stack([np.maximum(cx, w - cx) / fx, np.maximum(cy, h - cy) / fy], -1)
    elif scene == "nerfstudio":
        return blender.capture_poses(scene_dir)[0], None, None
    else:
        return None, None, None
    return found["poses"], found["bounds"], tan


def corner_rays(poses, tan):
    """The directions [N, 4, 3] in world axes of the rays through each view's image corners, 1 deep along its
    -z: poses [N, 4, 4], tan [N, 2] (views_of's half-width and half-height at depth 1)."""
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    d = np.concatenate([signs * tan[:, None], -np.ones((len(tan), 4, 1))], -1)  # [N, 4, 3] in the camera
    return np.einsum("nij,nkj->nki", poses[:, :3, :3], d)


def ndc_spread(poses, tan):
    """How far beyond the mean camera's frustum the views see, at infinity: the largest |x'| or |y'| the rays
    through their image corners reach there, x' = -(d_x / d_z) / (the views' median half-width at depth 1),
    in the mean camera's axes (normalised poses: it looks down -z); inf for a ray that does not go forward.
    NDC maps the half-space in front of the mean camera into its cube [-1, 1]^3 along x' and y': a view turned
    from it stretches x' and y' (a corner's reach grows as the tangent of its angle) across space that its
    samples, even in disparity, spend little on; beyond the half-space nothing is mapped at all."""
    d = corner_rays(poses, tan)
    if not (d[..., 2] < 0).all():
        return math.inf
    return float((np.abs(d[..., :2] / d[..., 2:]) / np.median(tan, 0)).max())


def in_box(poses, bounds, tan, half):
    """Whether every point a view sees between its depth bounds lies in the box +-half: a view's frustum cut at
    its bounds is convex and so is the box, so it lies inside where its 8 corners do (the rays through the
    image's corners at t = near and far)."""
    d = corner_rays(poses, tan)
    ends = poses[:, None, None, :3, 3] + bounds[:, :, None, None] * d[:, None]  # [N, near | far, 4, 3]
    return bool(np.abs(ends).max() <= half)


def settings(scene_dir, factor=0, space="auto", res=0):
    """The scene's settings (the module says which): layout, factor, scene_space, near, far, bound,
    testskip, white_bkgd (None: the user's) and a line that says what was decided and why."""
    scene = kind(scene_dir)
    if scene == "synthetic":
        if space == "ndc":
            raise DataError(f"scene_space ndc is for forward-facing captures: {scene_dir}'s cameras look around it")
        if space == "contract":
            raise DataError(
                f"scene_space contract is for captures: {scene_dir} is a Blender scene, nothing beyond its box"
            )
        says = "Blender scene in the box +-1.5"
        return dict(layout=scene, factor=factor, scene_space="box", near=2.0, far=6.0, bound=1.5, testskip=8,
                    white_bkgd=None, says=says)  # fmt: skip
    factor = factor or (llff.factor_for(scene_dir, res) if scene == "llff" else 0)
    poses, bounds, tan = views_of(scene_dir, factor)
    angle = float(llff.view_angles(poses).max())
    spread = ndc_spread(poses, tan) if tan is not None else math.inf
    forward = angle <= FORWARD_ANGLE and spread <= NDC_REACH and bounds is not None
    space = "ndc" if space == "auto" and forward else space
    if space == "ndc" and (bounds is None or angle >= 90):
        why = "it has no depth bounds" if bounds is None else f"a view looks {angle:.0f} degrees from the mean"
        raise DataError(f"scene_space ndc: {scene_dir} cannot go in NDC: {why}")
    choice = colmap.model_choice(scene_dir) if scene == "colmap" else ""
    why = f"{scene} capture{choice}, views within {angle:.0f} degrees of their mean"
    if angle <= FORWARD_ANGLE and spread > NDC_REACH:
        why += f" but seeing {spread:.3g}x beyond the mean camera's frustum (NDC holds {NDC_REACH:g}x)"
    if space == "ndc":
        found = dict(near=0.0, far=1.0, bound=1.0, says=f"{why}: forward-facing, in NDC")
    else:
        poses, bounds, tan = views_of(scene_dir, factor, spherical=True)
        reach = np.linalg.norm(poses[:, :3, 3], axis=-1).max() + CAPTURE_BOX * 3**0.5
        if space == "auto":
            space = "box" if bounds is not None and in_box(poses, bounds, tan, CAPTURE_BOX) else "contract"
        near = NEAR if bounds is None else 0.9 * bounds.min()
        if space == "box":  # a ray leaves the box by t = reach
            far, says = reach if bounds is None else min(bounds.max(), reach), f"in the box +-{CAPTURE_BOX:g}"
        else:
            far = FAR if bounds is None else max(bounds.max(), reach)
            says = "contracted beyond radius 1 (the cameras' RMS distance) about the point their axes pass nearest"
        found = dict(near=float(near), far=float(far), bound=CAPTURE_BOX, says=f"{why}: {says}")
    return dict(found, layout=scene, factor=factor, scene_space=space, testskip=1, white_bkgd=False)


def load(scene_dir, split, res=0, skip=1, background=1.0, factor=0, space="box"):
    """Every skip-th view of a split at width res as Views (float32 cameras), from the form every reader's
    load gives (data/__init__.py): transparent images composited on the background (a capture's have their
    background removed), captures in the box of space box (spherify)."""
    scene, spherical = kind(scene_dir), space != "ndc"
    if scene == "llff":
        views = llff.load(scene_dir, split, res, skip, factor, spherical, background)
    elif scene == "colmap":
        views = colmap.load(scene_dir, split, res, skip, spherical, background)
    else:
        views = blender.load(scene_dir, split, res, background, skip)
    images, alphas, poses, (height, width, intrinsics, dist, ndc), depths = views
    focal, center = intrinsics[:, :2].float(), intrinsics[:, 2:].float()
    return Views(
        images, alphas, poses, Camera(height, width, focal, center, None if dist is None else dist.float(), ndc), depths
    )


def scene_folder(cfg):
    """The folder of cfg's scene (cfg: nerf_single's Config): a built-in one written under ./data, where the
    program runs, on first use."""
    return folder(cfg.scene_dir, cfg.res, "data")


def resolve(cfg):
    """cfg with the scene's own settings where it leaves them to it (0, auto: settings() says what a scene
    decides), and the line that says so."""
    found = settings(scene_folder(cfg), cfg.factor, cfg.scene_space, cfg.res)
    mine = {k: getattr(cfg, k) or v for k, v in found.items() if k in ("factor", "near", "far", "bound", "testskip")}
    if not mine["near"] < mine["far"]:  # one of them given, the other the scene's
        whose = {k: "given" if getattr(cfg, k) else "the scene's" for k in ("near", "far")}
        raise DataError(
            f"near {mine['near']:g} ({whose['near']}) is not below far {mine['far']:g} ({whose['far']}): every sample "
            f"would lie on an empty interval; give both, or neither"
        )
    white_bkgd = cfg.white_bkgd if found["white_bkgd"] is None else found["white_bkgd"]
    return dataclasses.replace(cfg, **mine, scene_space=found["scene_space"], white_bkgd=white_bkgd), found["says"]


def video_path(cfg, n_frames, path="auto"):
    """camera_path of cfg's scene, in its space."""
    return camera_path(scene_folder(cfg), n_frames, cfg.factor, cfg.scene_space, cfg.near, cfg.far, path)


def background(cfg):
    """The colour (grey level) transparent images are composited on: white (white_bkgd) or black."""
    return 1.0 if cfg.white_bkgd else 0.0


def train_split(cfg):
    """The views cfg's run trains on: a capture's every view but the test views where it reports on test
    (holdout test: the paper's protocol), its train views where it chooses settings on val; a synthetic
    scene's train split (its val and test splits are views of their own)."""
    return "train+val" if cfg.holdout == "test" and kind(scene_folder(cfg)) != "synthetic" else "train"


def load_views(cfg, split, skip=1):
    """Every skip-th view of a split of cfg's scene at width cfg.res: Views, with each view's Camera."""
    return load(scene_folder(cfg), split, cfg.res, skip, background(cfg), cfg.factor, cfg.scene_space)


def view_camera(camera, k):
    """The Camera of view k of a split's."""
    dist = None if camera.dist is None else camera.dist[k]
    return camera._replace(focal=camera.focal[k], center=camera.center[k], dist=dist)


PATHS = ("orbit", "arc", "spiral")  # a video's camera paths (camera_path); the spiral is a capture's


def camera_path(scene_dir, n_frames, factor=0, space="box", near=2.0, far=6.0, path="auto"):
    """A video's camera-to-world poses [n_frames, 4, 4] (float32) along `path`, from the scene's own cameras (a
    synthetic scene's test cameras): orbit, a circle at their centre, up, height and radius (circle); arc, the same
    over the azimuths they span and back; spiral, the original code's around their average camera (a capture's:
    its depths from the bounds, else from near and far). auto: the spiral for a forward-facing scene (ndc), else
    the orbit where the cameras go around (no gap of more than ARC_GAP between their azimuths), else the arc."""
    poses, bounds = cameras(scene_dir, factor, spherical=space != "ndc")
    if poses is None:
        if path == "spiral":
            raise DataError(f"path spiral is a capture's: {scene_dir}'s cameras look around it")
        meta, where = blender.read_transforms(scene_dir, "test")
        poses = np.stack([blender.read_pose(where, k, frame) for k, frame in enumerate(meta["frames"])])
    return path_poses(poses, bounds, n_frames, space, near, far, path)


def path_poses(poses, bounds, n_frames, space="box", near=2.0, far=6.0, path="auto"):
    """camera_path's poses from the cameras [N, 4, 4] and depth bounds [N, 2] (or None) themselves."""
    if path not in ("auto", *PATHS):
        raise DataError(f"path must be auto or {', '.join(PATHS)}, got {path!r}")
    if path == "spiral" or path == "auto" and space == "ndc":
        return torch.from_numpy(llff.spiral(poses, np.array([[near, far]]) if bounds is None else bounds, n_frames))
    c = circle(poses)
    if path == "auto":
        gaps = np.diff(np.sort(c["azimuths"]), append=np.sort(c["azimuths"])[0] + 2 * np.pi)
        path = "orbit" if gaps.max() <= np.radians(ARC_GAP) else "arc"
    k = np.arange(n_frames) / n_frames
    if path == "orbit":
        angles = c["azimuths"][0] + 2 * np.pi * k
    else:  # from the first of the azimuths (going round from the widest gap) to the last, and back
        lo, span = c["start"], c["span"]
        angles = lo + span * 0.5 * (1 - np.cos(2 * np.pi * k))
    up, a, b = c["up"], c["axes"][0], c["axes"][1]
    eyes = c["centre"] + c["height"] * up + c["radius"] * (np.cos(angles)[:, None] * a + np.sin(angles)[:, None] * b)
    return torch.from_numpy(np.stack([llff._viewmatrix(eye - c["centre"], up, eye) for eye in eyes]).astype(np.float32))


ARC_GAP = 120.0  # degrees: cameras whose azimuths leave no larger gap go around the object (auto's orbit)
UPRIGHT = 0.2  # the cameras' right axes turn enough to give the up vector (circle) when s_1 >= this s_0


def circle(poses):
    """The circle a set of cameras [N, 4, 4] lies on, as a person walking around an object holds them: its centre,
    the point nearest every optical axis (least squares; the origin of a capture in its box); its up vector, the
    direction most nearly at right angles to every camera's right axis (a camera held upright has a level right
    axis: the smallest singular vector of the right axes; signed as the cameras' mean up axis, which serves
    instead where the right axes barely turn: s_1 < UPRIGHT s_0); the cameras' mean height above the centre
    along up and mean distance from that axis; orthonormal axes (a, b) across up, a towards the first camera;
    the cameras' azimuths about up from a; and the span of azimuths they cover, from `start`, the end of the
    widest gap between them."""
    right, y, o = poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 3]
    centre = llff.axes_centre(poses)[0]
    mean_up = y.mean(0) / np.linalg.norm(y.mean(0))
    _, sv, vt = np.linalg.svd(right)
    up = vt[2] if len(sv) > 1 and sv[1] >= UPRIGHT * sv[0] else mean_up
    up = up * np.sign(up @ mean_up or 1.0)
    rel = o - centre
    height = rel @ up
    across = rel - height[:, None] * up
    a = across[0] / np.linalg.norm(across[0])
    b = np.cross(up, a)
    azimuths = np.arctan2(across @ b, across @ a) % (2 * np.pi)
    order = np.sort(azimuths)
    gaps = np.diff(order, append=order[0] + 2 * np.pi)
    widest = int(gaps.argmax())
    start = order[(widest + 1) % len(order)]
    return dict(centre=centre, up=up, height=float(height.mean()), radius=float(np.linalg.norm(across, axis=-1).mean()),
                axes=(a, b), azimuths=azimuths, start=start, span=float(2 * np.pi - gaps[widest]))  # fmt: skip


def disparity(depth, space, near, far):
    """Depth as disparity over a scene's own range, 0 far to 1 near: 1 - t' in NDC (linear in disparity
    there), else 1 / depth from 1 / far to 1 / near (for a capture, its bounds')."""
    if space == "ndc":
        return (1.0 - depth).clamp(0, 1)
    near = max(near, 1e-3 * far)
    return ((1 / depth.clamp(min=near) - 1 / far) / (1 / near - 1 / far)).clamp(0, 1)


# Mikhailov's turbo colour map (2019) as Ruofei Du's polynomial fit: rows r, g, b; columns the powers x^0 .. x^5
TURBO = torch.tensor([[0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
                      [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
                      [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973]])  # fmt: skip
NO_HIT = 0.05  # a ray whose acc is below this hit nothing: white in depth maps (a colour turbo never takes)


def depth_map(depth, acc, space, near, far):
    """The picture [H, W, 3] of rendered depths [H, W] in a scene's space (scene_space, near, far): disparity
    through turbo (near red, far dark blue), white where no ray hit (acc < NO_HIT)."""
    rgb = (disparity(depth, space, near, far)[..., None] ** torch.arange(6.0)) @ TURBO.T
    return torch.where(acc[..., None] < NO_HIT, 1.0, rgb.clamp(0, 1))
