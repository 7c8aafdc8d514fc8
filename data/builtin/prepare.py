"""The built-in scene: analytic shapes ray-cast into the NeRF Blender format, with exact alpha
and depth, so that mini-NeRF runs (and is tested) with no download.

    python data/builtin/prepare.py --res 100      # writes data/builtin/100 (run from the project root)

`--scene_dir builtin` in nerf_single.py calls prepare(res) on first use. Per split it writes
transforms_<split>.json (lego's camera_angle_x, and instant-ngp's fl_x, fl_y, cx, cy, w, h,
which also say where an off-centre principal point lies) and per view an RGBA PNG plus its
z-depth as .npy. Alpha is whether the ray through a pixel's centre hits a shape; depth is
the hit's t along that ray's direction d, whose component along the viewing axis is 1 (0
where alpha is 0): the z-depth that volume rendering estimates. The cameras are written
here from their definition (a pinhole looking at the origin, OpenGL axes), not taken from
nerf_single.py, so the scene checks the renderer's cameras rather than repeating them.

    python data/builtin/prepare.py --kind forward --res 64   # data/builtin/forward-64, LLFF layout

The forward-facing scene (write_forward_scene) puts the same shapes before a textured floor
and wall, so that every pixel is opaque, as in a photograph, and sees them from cameras on a
small plane, as a hand-held capture does: in the LLFF layout (data/llff.py reads it) or, with
the same cameras and images, in this Blender layout, so that the two readers can be compared.

    python data/builtin/prepare.py --kind colmap --res 64    # data/builtin/colmap-64, a COLMAP model

The COLMAP scene (write_colmap_scene) is the forward-facing one as a capture that COLMAP could
have made: a camera a view (focal and principal point drawn per view), a distorting lens the
images are rendered through, the model in sparse/0/ and points3D seen by the views.

    python data/builtin/prepare.py --kind around --res 64    # data/builtin/around-64, LLFF layout

The walk-around scene (write_around_scene) is a capture that circles its object with the world
behind it: the shapes on a floor that runs out to 9, inside a textured dome of radius 40, seen
by cameras walked once around them at a phone's height, 64 x 48 through a wide lens.

    python data/builtin/prepare.py --kind around-fisheye --res 64   # data/builtin/around-fisheye-64

The same walk as a capture in one transforms.json (write_around_capture), seen through an
equidistant fisheye of AROUND_FISHEYE diagonal (OPENCV_FISHEYE, k1..k4 = 0), and its twin
(--kind around-pinhole): the same cameras through a pinhole of the same focal length, which has
the fisheye's angle a pixel at the centre and sees less around it.
"""

import argparse
import json
import math
import os
import shutil
import sys

import imageio.v2 as imageio
import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from data import colmap, lens  # noqa: E402

# every shape lies within radius 1.9 of the origin: seen from radius 4, each hit is inside
# the default near = 2, far = 6
SPHERES = [  # centre, radius, look
    ((-0.45, -0.3, -0.15), 0.5, "checker"),
    ((0.5, 0.4, -0.25), 0.4, "glossy"),  # a highlight that moves with the view direction
]
BOXES = [  # min corner, max corner, look
    ((-1.0, -1.0, -0.95), (1.0, 1.0, -0.65), "tiles"),
    ((0.15, -0.85, -0.65), (0.75, -0.25, 0.05), "stripes"),
    ((-0.04, 0.55, -0.65), (0.04, 0.63, 0.95), "pole"),  # thin: about 3 pixels wide at 100x100
]
LIGHT = (0.4, -0.3, 0.85)
SPLITS = {"train": 100, "val": 40, "test": 40}
CAMERA_ANGLE_X = 0.6911  # lego's
RADIUS = 4.0
# the forward-facing scene: the same shapes before a floor and a wall that fill every view
# (opaque, like a photograph), seen by cameras on a plane, all looking at the origin
BACKDROP = [  # min corner, max corner, look
    ((-8.0, -8.0, -1.3), (8.0, 3.0, -0.96), "backdrop"),  # the floor, just under the tiles
    ((-8.0, 3.0, -1.3), (8.0, 3.4, 8.0), "backdrop"),  # the wall behind the shapes
]
FORWARD_EYE = (1.2, -3.6, 1.6)  # the cameras' plane passes through here, about RADIUS from the origin
FORWARD_SPREAD = 0.6  # camera offsets within +-this in the plane's right and up axes
# the COLMAP scene's lens (k1, k2, p1, p2, k3): barrel distortion and a tilted sensor, as a wide phone lens has
COLMAP_DISTORTION = (-0.2, 0.03, 0.002, -0.003, 0.0)  # about 2 px at the corners of 64 px
COLMAP_POINTS = 300  # about as many surface points in its points3D
# the walk-around scene: cameras walking around the shapes at a phone's height, a floor and a dome far beyond them
AROUND_RADIUS, AROUND_HEIGHT = 3.2, 0.9  # the cameras' distance from the vertical axis and height above the origin
AROUND_FOV = 1.05  # radians across the width: a phone's wide lens (about 60 degrees)
AROUND_FLOOR = ((-9.0, -9.0, -1.3), (9.0, 9.0, -0.96), "ground")  # just under the tiles, out to 9
AROUND_DOME = 40.0  # the dome's radius: 12 times the cameras' distance from the shapes
AROUND_FISHEYE = math.radians(150.0)  # the fisheye's field of view across its diagonal
AROUND_FAR = 10.0  # beyond this from the origin a hit is the background: the dome, the floor's corners (cast_around)


def look_at(eye):
    """Camera-to-world [4, 4] of a camera at `eye` looking at the origin, with the world's z
    up: the camera's -z axis is the viewing direction, x points right, y up."""
    eye = torch.tensor(eye, dtype=torch.float64)
    back = eye / eye.norm()
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), back)
    right = right / right.norm()
    up = torch.linalg.cross(back, right)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, back, eye
    return c2w


def pinhole_rays(c2w, width, height, focal, center):
    """Rays through the pixel centres (column i + 0.5, row j + 0.5; row 0 at the top) with
    direction components (x, y, -1) in camera space: [height * width, 3] each."""
    j, i = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    cam = torch.stack([(i + 0.5 - center[0]) / focal, -(j + 0.5 - center[1]) / focal, -torch.ones_like(i)], -1)
    rays_d = cam.reshape(-1, 3) @ c2w[:3, :3].T
    return c2w[:3, 3].expand_as(rays_d), rays_d


def hit_sphere(o, d, c, r):
    """Smallest t > 0 with |o + t d - c| = r (inf where the ray misses), and the normal."""
    oc = o - torch.tensor(c, dtype=o.dtype)
    a, b, q = (d * d).sum(-1), 2 * (d * oc).sum(-1), (oc * oc).sum(-1) - r * r
    disc = b * b - 4 * a * q
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    t = torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, math.inf))
    return t, (o + t[:, None] * d - torch.tensor(c, dtype=o.dtype)) / r


def hit_box(o, d, lo, hi):
    """Entry t of the axis-aligned box [lo, hi] (inf where the ray misses), and the normal of
    the face it enters through. Per axis the ray is inside the slab between its two planes
    for t in [min(t1, t2), max(t1, t2)]; a zero direction component is inside for every t
    or for none."""
    lo, hi = torch.tensor(lo, dtype=o.dtype), torch.tensor(hi, dtype=o.dtype)
    zero = d == 0
    safe = torch.where(zero, torch.ones_like(d), d)
    t1, t2 = (lo - o) / safe, (hi - o) / safe
    inside = (o >= lo) & (o <= hi)
    inf = torch.full_like(d, math.inf)
    t_lo = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    t_in, axis = t_lo.max(-1)
    t = torch.where((t_in <= t_hi.min(-1).values) & (t_in > 0), t_in, torch.full_like(t_in, math.inf))
    normal = -torch.nn.functional.one_hot(axis, 3).to(o.dtype) * torch.sign(d)
    return t, normal


def shade(look, p, n, d):
    """Colour of surface points p with normals n seen along d: a texture times diffuse light,
    plus a view-dependent Blinn-Phong highlight on the glossy sphere."""
    light = torch.tensor(LIGHT, dtype=p.dtype)
    light = light / light.norm()
    diffuse = 0.35 + 0.65 * (n @ light).clamp(min=0)[:, None]

    def two(mask, a, b):
        return torch.where(mask[:, None], torch.tensor(a, dtype=p.dtype), torch.tensor(b, dtype=p.dtype))

    if look == "checker":  # 8 x 4 squares in longitude and latitude
        lon, lat = torch.atan2(n[:, 1], n[:, 0]), torch.asin(n[:, 2].clamp(-1, 1))
        odd = (torch.floor(lon / (math.pi / 4)) + torch.floor(lat / (math.pi / 4))) % 2 == 1
        base = two(odd, (0.95, 0.55, 0.1), (0.35, 0.12, 0.05))
    elif look == "tiles":
        base = two(
            (torch.floor(p[:, 0] / 0.25) + torch.floor(p[:, 1] / 0.25)) % 2 == 1, (0.8, 0.78, 0.7), (0.3, 0.55, 0.35)
        )
    elif look == "stripes":
        base = two(torch.sin(2 * math.pi * p[:, 2] / 0.2) > 0, (0.85, 0.15, 0.15), (0.95, 0.85, 0.3))
    elif look == "pole":
        base = torch.tensor((0.12, 0.12, 0.15), dtype=p.dtype).expand_as(p)
    elif look == "backdrop":  # smooth blotches, coarse enough to be seen at 64 px: (x, y + z) maps floor and wall
        w = 0.5 + 0.5 * torch.sin(2 * math.pi * p[:, 0] / 0.9) * torch.sin(2 * math.pi * (p[:, 1] + p[:, 2]) / 0.7)
        base = torch.tensor((0.6, 0.52, 0.42), dtype=p.dtype) * w[:, None] + torch.tensor(
            (0.2, 0.28, 0.38), dtype=p.dtype
        ) * (1 - w[:, None])
    elif look == "ground":  # blotches 3 apart: seen from a phone's height, the far floor is not noise at 32 px
        w = 0.5 + 0.5 * torch.sin(2 * math.pi * p[:, 0] / 3.0) * torch.sin(2 * math.pi * p[:, 1] / 2.5)
        light, dark = (torch.tensor(c, dtype=p.dtype) for c in ((0.55, 0.5, 0.4), (0.25, 0.3, 0.3)))
        base = light * w[:, None] + dark * (1 - w[:, None])
    elif look == "dome":  # by direction, bands 15 degrees apart in azimuth; unlit, as a sky is
        lon, lat = torch.atan2(p[:, 1], p[:, 0]), torch.asin((p[:, 2] / p.norm(dim=-1)).clamp(-1, 1))
        w = (0.5 + 0.5 * torch.sin(24 * lon) * torch.cos(12 * lat))[:, None]
        sky, haze = (torch.tensor(c, dtype=p.dtype) for c in ((0.55, 0.7, 0.9), (0.9, 0.8, 0.6)))
        return (sky * w + haze * (1 - w)).clamp(0, 1)
    else:  # glossy
        base = torch.tensor((0.15, 0.3, 0.85), dtype=p.dtype).expand_as(p)
    rgb = base * diffuse
    if look == "glossy":
        h = light - d / d.norm(dim=-1, keepdim=True)
        h = h / h.norm(dim=-1, keepdim=True)
        rgb = rgb + 0.9 * ((n * h).sum(-1).clamp(min=0) ** 40)[:, None]
    return rgb.clamp(0, 1)


def cast(rays_o, rays_d, spheres=None, boxes=None):
    """Nearest hit among the shapes (SPHERES and BOXES unless given): (t [R], rgb [R, 3],
    hit [R]), in float64."""
    shapes = [(hit_sphere(rays_o, rays_d, c, r), look) for c, r, look in (SPHERES if spheres is None else spheres)] + [
        (hit_box(rays_o, rays_d, lo, hi), look) for lo, hi, look in (BOXES if boxes is None else boxes)
    ]
    t, nearest = torch.stack([t for (t, _), _ in shapes]).min(0)
    hit = torch.isfinite(t)
    rgb = torch.zeros_like(rays_o)
    for s, ((_, normal), look) in enumerate(shapes):
        m = hit & (nearest == s)
        rgb[m] = shade(look, rays_o[m] + t[m, None] * rays_d[m], normal[m], rays_d[m])
    return torch.where(hit, t, torch.zeros_like(t)), rgb, hit


def write_scene(root, width=100, height=None, center=None, seed=0, splits=None):
    """Write the scene to root. Cameras lie on the upper hemisphere at RADIUS, drawn from
    `seed`, evenly in area, looking at the origin."""
    height = height or width
    cx, cy = center or (width / 2, height / 2)
    f = 0.5 * width / math.tan(0.5 * CAMERA_ANGLE_X)
    rng = np.random.default_rng(seed)
    for split, n in (splits or SPLITS).items():
        os.makedirs(os.path.join(root, split), exist_ok=True)
        frames = []
        for k in range(n):
            azimuth, z = rng.uniform(-math.pi, math.pi), rng.uniform(0.1, 0.95)
            eye = RADIUS * np.array(
                [math.sqrt(1 - z * z) * math.cos(azimuth), math.sqrt(1 - z * z) * math.sin(azimuth), z]
            )
            c2w = look_at(eye.tolist())
            t, rgb, hit = cast(*pinhole_rays(c2w, width, height, f, (cx, cy)))
            rgba = torch.cat([rgb, hit[:, None].double()], -1).reshape(height, width, 4)
            name = f"{split}/r_{k}"
            imageio.imwrite(os.path.join(root, name + ".png"), (rgba.numpy() * 255 + 0.5).astype(np.uint8))
            np.save(os.path.join(root, name + "_depth.npy"), t.reshape(height, width).float().numpy())
            frames.append(
                {"file_path": "./" + name, "depth_file_path": f"./{name}_depth.npy", "transform_matrix": c2w.tolist()}
            )
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as fh:
            json.dump(
                {
                    "camera_angle_x": CAMERA_ANGLE_X,
                    "fl_x": f,
                    "fl_y": f,
                    "cx": cx,
                    "cy": cy,
                    "w": width,
                    "h": height,
                    "frames": frames,
                },
                fh,
                indent=1,
            )
    return root


def forward_cameras(n_views=24, seed=0):
    """Camera-to-world [n_views, 4, 4] (float64, OpenGL axes) of the forward-facing scene: one
    per cell of a near-square grid on the plane through FORWARD_EYE that faces the origin,
    row by row from the top left, jittered within its cell (drawn from `seed`) and within
    FORWARD_SPREAD of FORWARD_EYE, each looking at the origin."""
    base = look_at(FORWARD_EYE)
    cols = math.ceil(math.sqrt(n_views))
    rows = math.ceil(n_views / cols)
    rng = np.random.default_rng(seed)
    c2ws = []
    for k in range(n_views):
        row, col = divmod(k, cols)
        # cell centres in [-1, 1], each moved by up to 0.6 of its half-width: never out of the grid
        x = -1 + (2 * col + 1) / cols + rng.uniform(-0.6, 0.6) / cols
        y = 1 - (2 * row + 1) / rows + rng.uniform(-0.6, 0.6) / rows
        eye = base[:3, 3] + FORWARD_SPREAD * (x * base[:3, 0] + y * base[:3, 1])
        c2ws.append(look_at(eye.tolist()))
    return torch.stack(c2ws)


def view_names(n_views):
    """view_<k> of every view, zero-padded so that the names sort in view order."""
    return [f"view_{k:0{max(3, len(str(n_views - 1)))}d}" for k in range(n_views)]


def write_forward_scene(root, width=64, height=None, n_views=24, seed=0, layout="llff"):
    """Write the forward-facing scene to root: forward_cameras(n_views, seed), lego's angle
    along the width, the principal point at the centre; every pixel hits the shapes or the
    backdrop. layout "llff": poses_bounds.npy (LLFF axes: down, right, back; h, w, f; near
    and far = the least and greatest z-depth the view sees), images/view_<k>.png and
    images_2/ at half size (area average of the 8-bit images, as a resize tool makes it).
    layout "blender": the same images, transforms_<split>.json with fl_x, fl_y, cx, cy, w, h
    and a depth_file_path per frame (depth/view_<k>.npy, z-depth), split as data/llff.py's
    splits() splits the LLFF layout (test: k % 8 == 0, val: k % 8 == 4, train: the rest)."""
    if layout not in ("llff", "blender"):
        raise ValueError(f"layout must be 'llff' or 'blender', got {layout!r}")
    height = height or width
    f = 0.5 * width / math.tan(0.5 * CAMERA_ANGLE_X)
    c2ws = forward_cameras(n_views, seed)
    names = view_names(n_views)
    imgs, depths = [], []
    for c2w in c2ws:
        t, rgb, hit = cast(*pinhole_rays(c2w, width, height, f, (width / 2, height / 2)), boxes=BOXES + BACKDROP)
        if not hit.all():
            raise RuntimeError("a ray of the forward-facing scene misses the backdrop: FORWARD_EYE or BACKDROP moved?")
        imgs.append((rgb.reshape(height, width, 3).numpy() * 255 + 0.5).astype(np.uint8))
        depths.append(t.reshape(height, width).numpy())
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    for name, img in zip(names, imgs):
        imageio.imwrite(os.path.join(root, "images", name + ".png"), img)
    if layout == "llff":
        write_llff(root, names, imgs, c2ws, depths, f)
    else:
        os.makedirs(os.path.join(root, "depth"), exist_ok=True)
        frames = {"train": [], "val": [], "test": []}
        for k, (name, c2w, depth) in enumerate(zip(names, c2ws, depths)):
            np.save(os.path.join(root, "depth", name + ".npy"), depth.astype(np.float32))
            split = "test" if k % 8 == 0 else "val" if k % 8 == 4 else "train"
            frames[split].append(
                {
                    "file_path": f"./images/{name}",
                    "depth_file_path": f"./depth/{name}.npy",
                    "transform_matrix": c2w.tolist(),
                }
            )
        for split, fr in frames.items():
            with open(os.path.join(root, f"transforms_{split}.json"), "w") as fh:
                json.dump(
                    {
                        "camera_angle_x": CAMERA_ANGLE_X,
                        "fl_x": f,
                        "fl_y": f,
                        "cx": width / 2,
                        "cy": height / 2,
                        "w": width,
                        "h": height,
                        "frames": fr,
                    },
                    fh,
                    indent=1,
                )
    return root


def write_llff(root, names, imgs, c2ws, depths, f):
    """The LLFF layout of views already in root/images: images_2/ at half size (area average of the 8-bit
    images, as a resize tool makes it) and poses_bounds.npy (LLFF axes: down, right, back; h, w, f; near and
    far = the least and greatest z-depth the view sees)."""
    height, width = imgs[0].shape[:2]
    os.makedirs(os.path.join(root, "images_2"), exist_ok=True)
    x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).double()
    half = torch.nn.functional.interpolate(x, size=(round(height / 2), round(width / 2)), mode="area")
    for name, img in zip(names, half.permute(0, 2, 3, 1).numpy()):
        imageio.imwrite(os.path.join(root, "images_2", name + ".png"), (img + 0.5).astype(np.uint8))
    rows = []
    for c2w, depth in zip(np.asarray(c2ws), depths):
        R = c2w[:3, :3]
        llff = np.stack([-R[:, 1], R[:, 0], R[:, 2]], 1)  # OpenGL (right, up, back) to (down, right, back)
        pose = np.concatenate([llff, c2w[:3, 3:], np.array([[height], [width], [f]], dtype=np.float64)], 1)
        rows.append(np.concatenate([pose.ravel(), [depth.min(), depth.max()]]))
    np.save(os.path.join(root, "poses_bounds.npy"), np.stack(rows))


def hit_dome(o, d, r):
    """The far t > 0 with |o + t d| = r: where a ray from inside the sphere of radius r about the origin
    leaves it (inf where none), and the inward normal."""
    a, b, q = (d * d).sum(-1), 2 * (d * o).sum(-1), (o * o).sum(-1) - r * r
    disc = b * b - 4 * a * q
    t = (-b + disc.clamp(min=0).sqrt()) / (2 * a)
    t = torch.where((disc >= 0) & (t > 0), t, torch.full_like(t, math.inf))
    return t, -(o + t[:, None] * d) / r


def around_cameras(n_views=48, seed=0, span=360.0, radius=AROUND_RADIUS):
    """Camera-to-world [n_views, 4, 4] (float64, OpenGL axes) of the walk-around scene: a walk around the
    shapes over `span` degrees of azimuth (once around: 360) at the height of a phone held by a person, `radius`
    from them (azimuths evenly spaced, each jittered by a quarter step; radius within 5%, height within 0.1),
    each looking at the origin."""
    rng = np.random.default_rng([seed, 2])
    c2ws = []
    for k in range(n_views):
        k_jittered = k + rng.uniform(-0.25, 0.25)
        azimuth = 2 * math.pi * k_jittered / n_views if span >= 360 else math.radians(span) * k_jittered / (n_views - 1)
        radius_k, z = radius * rng.uniform(0.95, 1.05), AROUND_HEIGHT + rng.uniform(-0.1, 0.1)
        c2ws.append(look_at([radius_k * math.cos(azimuth), radius_k * math.sin(azimuth), z]))
    return torch.stack(c2ws)


def cast_around(rays_o, rays_d, dome=AROUND_DOME):
    """The walk-around scene: the shapes on a floor that reaches AROUND_FLOOR, inside a textured dome of radius
    `dome`; (t, rgb, hit) as cast, and far, whether the hit lies beyond AROUND_FAR of the origin."""
    t, rgb, hit = cast(rays_o, rays_d, boxes=BOXES + [AROUND_FLOOR])
    t_dome, n = hit_dome(rays_o, rays_d, dome)
    dome = ~hit | (t_dome < t)
    rgb[dome] = shade("dome", rays_o[dome] + t_dome[dome, None] * rays_d[dome], n[dome], rays_d[dome])
    t = torch.where(dome, t_dome, t)
    far = (rays_o + t[:, None] * rays_d).norm(dim=-1) > AROUND_FAR
    return t, rgb, torch.isfinite(t), far


def write_around_scene(root, width=64, n_views=48, seed=0, span=360.0, radius=AROUND_RADIUS, dome=AROUND_DOME):
    """Write the walk-around scene to root in the LLFF layout (write_llff): around_cameras(n_views, seed, span, radius),
    AROUND_FOV across width x 3/4 width images, the dome at radius `dome` (beyond the floor's corners, 12.7);
    every pixel sees the shapes, the floor or the dome."""
    height = round(width * 3 / 4)
    f = 0.5 * width / math.tan(0.5 * AROUND_FOV)
    c2ws, names = around_cameras(n_views, seed, span, radius), view_names(n_views)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    imgs, depths = [], []
    for name, c2w in zip(names, c2ws):
        t, rgb, hit, _ = cast_around(*pinhole_rays(c2w, width, height, f, (width / 2, height / 2)), dome)
        if not hit.all():
            raise RuntimeError("a ray of the walk-around scene leaves the dome: AROUND_DOME moved?")
        imgs.append((rgb.reshape(height, width, 3).numpy() * 255 + 0.5).astype(np.uint8))
        depths.append(t.numpy())  # z-depth: the rays' directions are 1 deep
        imageio.imwrite(os.path.join(root, "images", name + ".png"), imgs[-1])
    write_llff(root, names, imgs, c2ws, depths, f)
    return root


def write_around_capture(root, width=64, n_views=48, seed=0, fisheye=True):
    """Write the walk-around scene to root as a capture in one transforms.json (data/blender.py reads it):
    around_cameras(n_views, seed), width x 3/4 width images through an equidistant fisheye of AROUND_FISHEYE
    across the diagonal (camera_model OPENCV_FISHEYE, k1..k4 = 0), or through a pinhole of the same focal
    length (PINHOLE). The fisheye's rays are its closed form, not data/lens.py's: a pixel at distance r_d
    from the principal point, in focal lengths, sees the angle theta = r_d from the axis, its direction
    (sin theta (x_d, -y_d) / r_d, -cos theta) in camera space (OpenGL axes)."""
    height = round(width * 3 / 4)
    f = 0.5 * math.hypot(width, height) / (AROUND_FISHEYE / 2)
    c2ws, names = around_cameras(n_views, seed), view_names(n_views)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    frames = []
    for name, c2w in zip(names, c2ws):
        rays_o, rays_d = pinhole_rays(c2w, width, height, f, (width / 2, height / 2))
        if fisheye:  # the pinhole's direction (x_d, -y_d, -1) in camera space gives the pixel's (x_d, y_d)
            cam = rays_d @ c2w[:3, :3]
            theta = cam[:, :2].norm(dim=-1)
            s = torch.where(theta > 0, torch.sin(theta) / theta, 1.0)
            rays_d = torch.stack([cam[:, 0] * s, cam[:, 1] * s, -torch.cos(theta)], -1) @ c2w[:3, :3].T
        _, rgb, hit, _ = cast_around(rays_o, rays_d)
        if not hit.all():
            raise RuntimeError("a ray of the walk-around scene leaves the dome: AROUND_DOME moved?")
        img = (rgb.reshape(height, width, 3).numpy() * 255 + 0.5).astype(np.uint8)
        imageio.imwrite(os.path.join(root, "images", name + ".png"), img)
        frames.append({"file_path": f"images/{name}", "transform_matrix": c2w.tolist()})
    meta = dict(camera_model="OPENCV_FISHEYE" if fisheye else "PINHOLE", fl_x=f, fl_y=f, cx=width / 2, cy=height / 2)
    with open(os.path.join(root, "transforms.json"), "w") as fh:
        json.dump(dict(meta, w=width, h=height, frames=frames), fh, indent=1)
    return root


def lens_cameras(width=64, n_views=24, seed=0, distortion=True):
    """The COLMAP scene's lenses, drawn from `seed`, one a view of width x width images: intrinsics
    float64 [n_views, 4] (fx, fy, cx, cy in pixels): lego's focal times 0.9..1.1 across, that times
    0.99..1.01 down, the principal point within 0.05 width of the centre in each axis; and dist
    float64 [n_views, 5] (k1, k2, p1, p2, k3): COLMAP_DISTORTION, the lenses `distortion` gives (the five
    terms, or those of each view [n_views, 5]), or zeros without distortion."""
    rng = np.random.default_rng([seed, 1])  # a stream of its own: forward_cameras draws from `seed`
    fx = 0.5 * width / math.tan(0.5 * CAMERA_ANGLE_X) * rng.uniform(0.9, 1.1, n_views)
    fy = fx * rng.uniform(0.99, 1.01, n_views)
    c = width / 2 + width * rng.uniform(-0.05, 0.05, (n_views, 2))
    lens = COLMAP_DISTORTION if distortion is True else distortion if distortion is not False else (0.0,) * 5
    dist = np.broadcast_to(np.asarray(lens, np.float64), (n_views, 5)).copy()
    return np.stack([fx, fy, c[:, 0], c[:, 1]], 1), dist


def lens_rays(c2w, width, height, intrinsics, k, pixels=None):
    """Rays [P, 3] (origins, directions) that land on pixels [P, 2] (x right, y down, in pixels;
    default: every pixel's centre, column i + 0.5 and row j + 0.5, row by row) of a camera with
    intrinsics (fx, fy, cx, cy) and OpenCV's lens distortion k (k1, k2, p1, p2, k3): a pixel's
    distorted normalised coordinates ((u - cx) / fx, (v - cy) / fy) undistorted (lens.undistort)
    to (x, y), direction (x, -y, -1) in camera space (OpenGL axes). k zero: pinhole_rays' rays."""
    if pixels is None:
        j, i = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
        pixels = np.stack([i.ravel(), j.ravel()], -1)
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    xd, yd = (torch.from_numpy(v) for v in ((pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy))
    x, y, _ = lens.undistort(xd, yd, torch.from_numpy(np.asarray(k, np.float64)))
    rays_d = torch.stack([x, -y, -torch.ones_like(x)], -1) @ c2w[:3, :3].T
    return c2w[:3, 3].expand_as(rays_d), rays_d


def lens_project(c2w, intrinsics, k, points):
    """Where world points [P, 3] land in a camera (c2w, intrinsics, distortion k as lens_rays):
    pixels [P, 2] (x right, y down) and depths [P] along its viewing axis (<= 0: behind it)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    cam = (points - c2w[:3, 3].numpy()) @ c2w[:3, :3].numpy()  # camera space, OpenGL axes
    depth = -cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xu, yu = (torch.from_numpy(v) for v in (cam[:, 0] / depth, -cam[:, 1] / depth))
    xd, yd = (v.numpy() for v in lens.distort(xu, yu, torch.from_numpy(np.asarray(k, np.float64))))
    return np.stack([fx * xd + cx, fy * yd + cy], -1), depth


def write_colmap_scene(root, width=64, n_views=24, seed=0, binary=True, distortion=True):
    """Write the forward-facing scene as a COLMAP capture to root: forward_cameras(n_views, seed),
    each view with a camera of its own (lens_cameras: OPENCV with COLMAP_DISTORTION, or PINHOLE
    without distortion), width x width images rendered through the lens (lens_rays: the ray that
    lands on each pixel centre, after the distortion) as images/view_<k>.png (RGB), and the model
    in sparse/0/ (colmap.write_model, .bin or .txt) in COLMAP's convention: world-to-camera, camera
    axes right, down, forward. points3D: about COLMAP_POINTS surface points, the hits of rays
    through random positions in every view, each with the track of the views that see it (in
    front, inside the image and not hidden: the ray from that camera to the point hits nothing
    before it) and its 2D point in each, so that colmap.read's bounds come from what the views see."""
    c2ws = forward_cameras(n_views, seed)
    intrinsics, dist = lens_cameras(width, n_views, seed, distortion)
    boxes = BOXES + BACKDROP

    def trace(rays_o, rays_d):
        t, rgb, hit = cast(rays_o, rays_d, boxes=boxes)
        if not hit.all():
            raise RuntimeError(
                "a ray of the COLMAP scene misses the backdrop: FORWARD_EYE, BACKDROP or the lens moved?"
            )
        return rays_o + t[:, None] * rays_d, (rgb.numpy() * 255 + 0.5).astype(np.uint8)

    def through_lenses(pixels=None):  # every view's rays (lens_rays), cast at once
        rays = [lens_rays(c2w, width, width, k, d, pixels) for c2w, k, d in zip(c2ws, intrinsics, dist)]
        return trace(torch.cat([o for o, _ in rays]), torch.cat([d for _, d in rays]))

    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    names = [name + ".png" for name in view_names(n_views)]
    for name, img in zip(names, through_lenses()[1].reshape(n_views, width, width, 3)):
        imageio.imwrite(os.path.join(root, "images", name), img)
    rng = np.random.default_rng([seed, 2])
    xyz, rgb = through_lenses(rng.uniform(0, width, (math.ceil(COLMAP_POINTS / n_views), 2)))
    xyz = xyz.numpy()
    # the point itself lies at t = 1 along the ray from a camera to it: nearer, something hides it
    origins = c2ws[:, None, :3, 3].expand(n_views, len(xyz), 3).reshape(-1, 3)
    t = cast(origins, torch.from_numpy(xyz).repeat(n_views, 1) - origins, boxes=boxes)[0].reshape(n_views, -1)
    obs = [[] for _ in range(n_views)]  # a view's 2D points: (x, y, point3D_id)
    track = [[] for _ in xyz]
    for n, (c2w, k, d) in enumerate(zip(c2ws, intrinsics, dist)):
        pix, depth = lens_project(c2w, k, d, xyz)
        seen = (depth > 0) & (np.abs(t[n].numpy() - 1) < 1e-6) & (pix >= 0).all(1) & (pix < width).all(1)
        for p in np.flatnonzero(seen):
            track[p].append((n + 1, len(obs[n])))
            obs[n].append((*pix[p], p + 1))
    cameras = {
        n + 1: dict(
            model="OPENCV" if distortion is not False else "PINHOLE",
            width=width,
            height=width,
            params=np.concatenate([k, d[:4]]) if distortion is not False else k,
        )
        for n, (k, d) in enumerate(zip(intrinsics, dist))
    }
    images = {}
    for n, (name, c2w) in enumerate(zip(names, c2ws.numpy())):
        qvec, tvec = colmap.from_c2w(c2w)
        o = np.array(obs[n], np.float64).reshape(-1, 3)
        images[n + 1] = dict(
            qvec=qvec, tvec=tvec, camera_id=n + 1, name=name, xys=o[:, :2], point3D_ids=o[:, 2].astype(np.int64)
        )
    points = dict(ids=np.arange(1, len(xyz) + 1), xyz=xyz, rgb=rgb, track=track)
    colmap.write_model(os.path.join(root, "sparse", "0"), cameras, images, points, binary)
    return root


# kind: how prepare's message names it
KINDS = {"blender": "", "forward": "forward-facing ", "colmap": "COLMAP ", "around": "walk-around ",
         "around-fisheye": "walk-around fisheye ", "around-pinhole": "walk-around pinhole "}  # fmt: skip


def prepare(res, data_dir="data", kind="blender"):
    """The scene at width res, written if it is not there yet: kind "blender" (write_scene) in
    data_dir/builtin/<res>, "forward" (write_forward_scene, LLFF layout) in
    data_dir/builtin/forward-<res>, "colmap" (write_colmap_scene: binary model, distorted) in
    data_dir/builtin/colmap-<res>, "around" (write_around_scene, LLFF layout) in
    data_dir/builtin/around-<res>, "around-fisheye" and "around-pinhole" (write_around_capture, one
    transforms.json) in data_dir/builtin/around-fisheye-<res> and around-pinhole-<res>. Written into a
    temporary folder that is then renamed, so a crash never leaves a scene that looks complete. Returns
    its folder."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(map(repr, KINDS))}, got {kind!r}")
    root = os.path.join(data_dir, "builtin", str(res) if kind == "blender" else f"{kind}-{res}")
    if not os.path.isdir(root):
        tmp = f"{root}.tmp{os.getpid()}"
        print(f"writing the built-in {KINDS[kind]}scene to {root}")
        try:
            pinhole = lambda root, res: write_around_capture(root, res, fisheye=False)
            write = {"blender": write_scene, "forward": write_forward_scene, "colmap": write_colmap_scene,
                     "around": write_around_scene, "around-fisheye": write_around_capture,
                     "around-pinhole": pinhole}  # fmt: skip
            write[kind](tmp, res)
            os.rename(tmp, root)
        except OSError:
            if not os.path.isdir(root):  # another process may have renamed its copy first
                raise
        finally:  # also when interrupted
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--res", type=int, default=100, help="image width and height in pixels")
    p.add_argument("--data_dir", default="data", help="the scene goes to DATA_DIR/builtin/RES (KIND-RES)")
    p.add_argument(
        "--kind",
        choices=tuple(KINDS),
        default="blender",
        help="blender: the 360-degree Blender scene; forward: forward-facing, in the LLFF layout; colmap: the "
        "forward-facing scene as a COLMAP capture (a lens a view, distorted); around: a walk around the shapes, "
        "a floor and a dome far beyond them, in the LLFF layout; around-fisheye, around-pinhole: the walk as a "
        "capture in one transforms.json, through a 150-degree fisheye or a pinhole of its focal length",
    )
    args = p.parse_args(argv)
    if not 1 <= args.res <= 4096:
        p.error(f"--res must be in 1..4096, got {args.res}")
    prepare(args.res, args.data_dir, args.kind)


if __name__ == "__main__":
    main()
