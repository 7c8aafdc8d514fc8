"""Any scene, whatever its layout: the settings its cameras decide, its views and its cameras, each
through its layout's reader (data/README.md):

    synthetic    Blender transforms_<split>.json: rendered on transparency, cameras around the object
    llff         poses_bounds.npy (data/llff.py): a capture with each view's depth bounds
    colmap       sparse/0/ or sparse/ (data/colmap.py): a capture, bounds from the points each view sees
    nerfstudio   one transforms.json (data/blender.py): a capture without depth bounds

The settings a scene decides (settings), where the user leaves them to it:

  - synthetic scenes: the box [-1.5, 1.5]^3 of the Blender scenes, t in [2, 6], every 8th held-out
    view (their test split has 200), composited on the background.
  - captures keep their own background (no white), and their held-out views are already 1 in 8. A
    capture faces forward when every view direction lies within FORWARD_ANGLE of their mean; with
    depth bounds (llff, colmap) it then takes NDC (Appendix C): t' in [0, 1] and the grid over the
    NDC cube [-1, 1]^3. Any other capture goes in a box around what its cameras look at: the reader's
    spherify puts that at the origin and the cameras at radius 1; the box is +-CAPTURE_BOX, from 0.9
    of the nearest depth bound (NEAR without bounds) to the box's far side.
"""

import collections

import numpy as np
import torch

from data import DataError, blender, colmap, layout, llff
from data.builtin import prepare as builtin

# the cameras of a split's views: their image size; per view (fx, fy) [N, 2] and (cx, cy) [N, 2] in pixels and the lens
# distortion (k1, k2, p1, p2, k3) [N, 5] or None; and a capture's NDC projection scale (2 fx / W, 2 fy / H) or None.
# One view's Camera (view_camera) holds that view's [2], [2] and [5].
Camera = collections.namedtuple("Camera", "height width focal center dist ndc", defaults=(None, None))

# one split of a scene: images [N, H, W, 3] composited on the background, alphas [N, H, W], camera-to-world
# poses [N, 4, 4] (OpenGL axes: the camera looks down -z), the Camera, and z-depths [N, H, W] (0 where alpha is) or None
Views = collections.namedtuple("Views", "images alphas poses camera depths", defaults=(None,))

FORWARD_ANGLE = 30.0  # degrees: a capture faces forward when every view direction is within this of their mean
CAPTURE_BOX = 2.0  # the box around a capture's object: its cameras at radius 1, and the surroundings nearest them
NEAR = 0.05  # where samples start in a capture's box without depth bounds (cameras at radius 1)


BUILTIN = {"builtin": "blender", "builtin-forward": "forward", "builtin-colmap": "colmap"}  # name: the built-in kind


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
    scene = kind(scene_dir)
    if scene == "llff":
        found = llff.cameras(scene_dir, factor, spherical)
    elif scene == "colmap":
        found = colmap.cameras(scene_dir, spherical)
    elif scene == "nerfstudio":
        return blender.capture_poses(scene_dir)[0], None
    else:
        return None, None
    return found["poses"], found["bounds"]


def settings(scene_dir, factor=0, space="auto", res=0):
    """The scene's settings (the module says which): layout, factor, scene_space, near, far, bound,
    testskip, white_bkgd (None: the user's) and a line that says what was decided and why."""
    scene = kind(scene_dir)
    if scene == "synthetic":
        if space == "ndc":
            raise DataError(f"scene_space ndc is for forward-facing captures: {scene_dir}'s cameras look around it")
        says = "Blender scene in the box +-1.5"
        return dict(layout=scene, factor=factor, scene_space="box", near=2.0, far=6.0, bound=1.5, testskip=8,
                    white_bkgd=None, says=says)  # fmt: skip
    factor = factor or (llff.factor_for(scene_dir, res) if scene == "llff" else 0)
    poses, bounds = cameras(scene_dir, factor)
    angle = float(llff.view_angles(poses).max())
    forward = angle <= FORWARD_ANGLE and bounds is not None
    space = space if space != "auto" else "ndc" if forward else "box"
    if space == "ndc" and (bounds is None or angle >= 90):
        why = "it has no depth bounds" if bounds is None else f"a view looks {angle:.0f} degrees from the mean"
        raise DataError(f"scene_space ndc: {scene_dir} cannot go in NDC: {why}")
    found = dict(layout=scene, factor=factor, scene_space=space, testskip=1, white_bkgd=False)
    why = f"{scene} capture, views within {angle:.0f} degrees of their mean"
    if space == "ndc":
        return dict(found, near=0.0, far=1.0, bound=1.0, says=f"{why}: forward-facing, in NDC")
    poses, bounds = cameras(scene_dir, factor, spherical=True)
    reach = np.linalg.norm(poses[:, :3, 3], axis=-1).max() + CAPTURE_BOX * 3**0.5
    near, far = (NEAR, reach) if bounds is None else (0.9 * bounds.min(), min(bounds.max(), reach))
    says = f"{why}: in the box +-{CAPTURE_BOX:g} around what its cameras look at"
    return dict(found, near=float(near), far=float(far), bound=CAPTURE_BOX, says=says)


def load(scene_dir, split, res=0, skip=1, background=1.0, factor=0, space="box"):
    """Every skip-th view of a split at width res as Views (float32 cameras), from the form every reader's
    load gives (data/__init__.py): synthetic scenes composited on the background, captures in the box of
    space box (spherify)."""
    scene, spherical = kind(scene_dir), space == "box"
    if scene == "llff":
        views = llff.load(scene_dir, split, res, skip, factor, spherical)
    elif scene == "colmap":
        views = colmap.load(scene_dir, split, res, skip, spherical)
    else:
        views = blender.load(scene_dir, split, res, background, skip)
    images, alphas, poses, (height, width, intrinsics, dist, ndc), depths = views
    focal, center = intrinsics[:, :2].float(), intrinsics[:, 2:].float()
    return Views(
        images, alphas, poses, Camera(height, width, focal, center, None if dist is None else dist.float(), ndc), depths
    )


def view_camera(camera, k):
    """The Camera of view k of a split's."""
    dist = None if camera.dist is None else camera.dist[k]
    return camera._replace(focal=camera.focal[k], center=camera.center[k], dist=dist)


def camera_path(scene_dir, n_frames, factor=0, space="box", near=2.0, far=6.0):
    """A video's camera-to-world poses [n_frames, 4, 4]: for synthetic scenes an orbit at elevation 30 degrees,
    radius 4 (their test cameras'), for captures the original code's spiral around their average camera (its
    depths from the bounds, else from near and far)."""
    poses, bounds = cameras(scene_dir, factor, spherical=space == "box")
    if poses is None:
        angles = np.linspace(-180.0, 180.0, n_frames + 1)[:-1]
        return torch.stack([blender.pose_spherical(a, -30.0, 4.0) for a in angles])
    return torch.from_numpy(llff.spiral(poses, np.array([[near, far]]) if bounds is None else bounds, n_frames))
