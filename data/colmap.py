"""Read, check and write COLMAP sparse models (cameras, images, points3D; .bin or .txt).

    python data/colmap.py data/myscene          # what the model holds, or what is wrong with it

A scene is `images/<name>` beside a model in `sparse/0/` (or `sparse/`); of several models
(`sparse/0`, `sparse/1`, ...: parts of the scene COLMAP's mapper could not join) the one that
registers the most images is read, and the run's first log line says so (model_choice). `read` gives the model
as it is: OpenGL camera-to-world poses in COLMAP's own world frame, near/far bounds, intrinsics
and distortion per image, images ordered by name. `cameras` normalises them as the LLFF reader
normalises a capture (llff.normalise, and llff.spherify for cameras that look around an object),
and `load` gives a split's views in the form every reader's load gives (data/__init__.py), as
nerf_single.py reads them, split as an LLFF capture is (llff.splits).

Layouts (COLMAP's "Output Format" page): binary files are little-endian,
  cameras.bin   uint64 n; n x (int32 camera_id, int32 model_id, uint64 width, uint64 height,
                float64 params[k], k set by the model)
  images.bin    uint64 n; n x (int32 image_id, float64 qw qx qy qz, float64 tx ty tz, int32 camera_id,
                name as NUL-terminated bytes, uint64 m, m x (float64 x, float64 y, int64 point3D_id))
  points3D.bin  uint64 n; n x (uint64 point3D_id, float64 x y z, uint8 r g b, float64 error,
                uint64 l, l x (int32 image_id, int32 point2D_idx))
and the text files hold the same fields in that order, one record a line (`#` starts a comment);
images.txt has two lines an image, the second the POINTS2D triples (empty where there are none).
A point3D_id of -1 marks a 2D point without a 3D point. Other files of newer models (rigs,
frames) are not read. Each of the three files is read from .bin where there is one, else .txt.

Camera models: SIMPLE_PINHOLE (f, cx, cy), PINHOLE (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k),
RADIAL (f, cx, cy, k1, k2), OPENCV (fx, fy, cx, cy, k1, k2, p1, p2), whose distortion is OpenCV's
radial-tangential lens (k1, k2, p1, p2, k3) with the missing terms 0; and the fisheyes
SIMPLE_RADIAL_FISHEYE (f, cx, cy, k), RADIAL_FISHEYE (f, cx, cy, k1, k2), OPENCV_FISHEYE (fx, fy,
cx, cy, k1, k2, k3, k4): the equidistant lens (k1, k2, k3, k4), missing terms 0 (data/lens.py has
both). One capture's cameras are all fisheyes or none (a split's lenses are one model). COLMAP's
pixel centres lie at +0.5, as nerf_single.py's rays assume, so the intrinsics are used as they are.

Axes: COLMAP stores world-to-camera (R from the unit quaternion qw qx qy qz, t) with camera
axes x right, y down, z forward. `poses` inverts it to camera-to-world and negates the y and z
columns of the rotation: OpenGL's x right, y up, z back, as the Blender scenes have.

Bounds (as LLFF's imgs2poses): an image's near/far are the 0.1 and 99.9 percentiles (numpy's
linear interpolation) of the depths along its viewing axis of the 3D points whose tracks name
it; observed points at depth <= 0 (which no camera can see) are left out. An image that
observes no point takes the same percentiles of all points in front of it; with none in front
it is an error.

Checks, each a DataError naming the file: truncated or overlong .bin files, .txt lines with the
wrong number of fields or non-numbers (with the line number), unsupported camera models,
non-positive sizes or focal lengths, non-finite numbers, quaternions of norm 0, images whose
camera is missing, images missing from images/, lenses that fold the image or that
data/lens.py cannot undistort everywhere on it (see `check_lens`), fisheyes beside other cameras.
"""

import math
import os
import struct
import sys

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    import project_root  # noqa: F401
from data import DataError, composite, lens, llff, read_rgba, scaled, scene_parser, script, shrink  # noqa: E402

# name: (binary model id, parameter names)
MODELS = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
}
FISHEYES = ("OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")
MODEL_NAMES = {mid: name for name, (mid, _) in MODELS.items()}
# COLMAP's other models, named in the error that refuses them
OTHER_MODELS = {
    6: "FULL_OPENCV",
    7: "FOV",
    10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE",
}
SUPPORTED = ", ".join(MODELS)
NO_POINT = -1  # point3D_id of a 2D point without a 3D point
CHECK_GRID = 256  # check_lens undoes a lens at the pixel edges of a grid this many steps across and down at most


# ----------------------------------------------------------------------------- cameras
def intrinsics(camera):
    """(fx, fy, cx, cy) in pixels of a camera dict."""
    model, p = camera["model"], [float(v) for v in camera["params"]]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        return p[0], p[0], p[1], p[2]
    if model in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE"):
        return p[0], p[1], p[2], p[3]
    raise DataError(f"camera model {model!r} is not supported (supported: {SUPPORTED})")


def distortion(camera):
    """A camera dict's lens (data/lens.py): (k1, k2, p1, p2, k3), or a fisheye's (k1, k2, k3, k4), 0 where
    its model has no such term."""
    model, p = camera["model"], [float(v) for v in camera["params"]]
    k = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": p[3:4], "RADIAL": p[3:5], "OPENCV": p[4:8]}
    k.update(SIMPLE_RADIAL_FISHEYE=p[3:4], RADIAL_FISHEYE=p[3:5], OPENCV_FISHEYE=p[4:8])
    if model not in k:
        raise DataError(f"camera model {model!r} is not supported (supported: {SUPPORTED})")
    terms = lens.FISHEYE if model in FISHEYES else lens.RADTAN
    return tuple(k[model]) + (0.0,) * (len(terms) - len(k[model]))


def check_distortion(camera, where):
    """check_lens for a camera dict: a DataError naming `where` if its distortion folds the image."""
    who = f"camera {camera.get('id', '?')}"
    check_lens(intrinsics(camera), camera["width"], camera["height"], distortion(camera), where, who, camera["model"])


def check_lens(pinhole, w, h, k, where, who, model):
    """A DataError (naming `where`, and the camera as `who` with its `model`) unless lens k (data/lens.py:
    (k1, k2, p1, p2, k3), or a fisheye's (k1, k2, k3, k4)) of a w x h image with intrinsics pinhole (fx, fy,
    cx, cy) maps the undistorted image one to one onto the image, with a positive Jacobian, and
    lens.undistort finds the ray of every point of a grid over the image:
    - the radial part, exactly: g(s) = s (1 + c1 s^2 + c2 s^4 + ...) must be strictly increasing on
      [0, s*], s* where it reaches the farthest image corner's normalised radius r_c (g(s*) = r_c): for
      the radial-tangential lens s is the undistorted radius and c = (k1, k2, k3), for the fisheye the
      angle theta from the optical axis and c = (k1, k2, k3, k4). The first root s0 of g'(s) (a
      polynomial in s^2) must come after it: g(s0) > r_c. Beyond s0, outside the field of view, the
      polynomial is not asked about.
    - a fisheye's theta* below 90 degrees: rays are made 1 deep along the viewing axis (t is depth, as
      near, far and NDC take it), which a ray at 90 degrees or more from it cannot be.
    - lens.undistort converges (its residual test) at the pixel edges of the image, CHECK_GRID + 1 of
      them across and down at most, corners included. Refused rather than left out: a lens that the
      solver cannot invert at some pixels is one whose rays there nobody has checked, and the one line
      says what to do (undistort the images first) where dropped pixels would go on in silence.
    - the radial-tangential lens's full map, conservatively: the Jacobian determinant of the lens must
      be > 0 on a 201 x 201 grid over the disc of radius max(r*, |undistorted image points|) in
      undistorted normalised coordinates, a disc holding the whole undistorted image (a fisheye's is
      radial: its determinant g'(theta) g(theta) / (r_u (1 + r_u^2)) > 0 where g grows)."""
    fisheye = len(k) == len(lens.FISHEYE)
    if not (fisheye or any(k)):
        return
    fx, fy, cx, cy = pinhole
    c = k if fisheye else (k[0], k[1], k[4])
    s, terms = (
        ("theta", "k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8") if fisheye else ("r", "k1 r^2 + k2 r^4 + k3 r^6")
    )
    named = f"{who} ({model}, " + " ".join(f"k{n + 1}={v:g}" for n, v in enumerate(c)) + ")"
    whole = f"{who} ({model}, k={tuple(map(float, k))})"
    u, v = np.linspace(0.0, w, min(w, CHECK_GRID) + 1), np.linspace(0.0, h, min(h, CHECK_GRID) + 1)
    xd, yd = np.meshgrid((u - cx) / fx, (v - cy) / fy)  # the pixel edges in normalised coordinates
    r_c = float(np.hypot(xd, yd).max())  # at a corner
    g = lambda s: s * (1.0 + sum(cn * s ** (2 * n + 2) for n, cn in enumerate(c)))
    dg = lambda s: 1.0 + sum((2 * n + 3) * cn * s ** (2 * n + 2) for n, cn in enumerate(c))
    roots = np.roots([(2 * n + 3) * cn for n, cn in reversed(list(enumerate(c)))] + [1.0])
    real = [z.real for z in np.atleast_1d(roots) if abs(z.imag) <= 1e-9 * max(1.0, abs(z)) and z.real > 0]
    s0 = math.sqrt(min(real)) if real else math.inf
    if s0 < math.inf and not g(s0) > r_c:
        raise DataError(
            f"{where}: {named} folds the image: its radial distortion {s}(1 + {terms}) stops growing at "
            f"{s}={s0:.4g} (distorted radius {g(s0):.4g}) before the farthest corner's radius {r_c:.4g}, "
            f"so part of the image has no unique undistorted position"
        )
    lo, hi = 0.0, s0 if s0 < math.inf else max(1.0, r_c)
    for _ in range(64):  # with no root g' > 0 throughout, so g grows without bound
        if g(hi) >= r_c:
            break
        hi *= 2.0
    for _ in range(200):  # bisection for s*: g increases on [0, s0)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) < r_c else (lo, mid)
    s_star = hi
    if not (g(hi) >= r_c and (dg(np.linspace(0.0, s_star, 10001)) > 0).all()):  # the root finding checked
        raise DataError(
            f"{where}: {named} folds the image: its radial distortion does not grow steadily up to the "
            f"farthest corner's radius {r_c:.4g}"
        )
    if fisheye and s_star >= math.pi / 2:
        raise DataError(
            f"{where}: {named} sees {math.degrees(s_star):.1f} degrees from its axis at the farthest corner: rays "
            f"are made 1 deep along the axis, which one at 90 degrees or more cannot be: crop the images to less"
        )
    coefficients = torch.tensor(k, dtype=torch.float64)
    xu, yu, ok = (t.numpy() for t in lens.undistort(torch.from_numpy(xd), torch.from_numpy(yd), coefficients))
    if not ok.all():
        j, i = np.argwhere(~ok)[0]
        raise DataError(
            f"{where}: {whole} folds the image, or bends it more than Newton's method undoes: the undistorted "
            f"position of {int((~ok).sum())} of {ok.size} points of the image is not found (the first at pixel "
            f"({u[i]:g}, {v[j]:g})): undistort the images to a PINHOLE camera first (COLMAP's image_undistorter)"
        )
    if fisheye:
        return
    big_r = max(s_star, float(np.hypot(xu, yu).max()))
    grid = torch.linspace(-big_r, big_r, 201, dtype=torch.float64)
    gx, gy = torch.meshgrid(grid, grid, indexing="xy")
    inside = gx * gx + gy * gy <= big_r**2
    gx, gy = gx[inside], gy[inside]
    jxx, jxy, jyy = lens.radtan(gx, gy, coefficients)[2]
    det = jxx * jyy - jxy * jxy
    if not (det > 0).all():
        j = int(det.argmin())
        raise DataError(
            f"{where}: {whole} folds the image: the distortion's Jacobian determinant is {det[j].item():.3g} <= 0 "
            f"at the normalised point ({gx[j].item():.3g}, {gy[j].item():.3g}) within the image's extent "
            f"(undistorted radius {big_r:.3g})"
        )


def check_camera(cid, camera, where):
    """Sizes, focal lengths and numbers of a camera dict; its distortion must not fold."""
    params = np.asarray(camera["params"], np.float64)
    if camera["width"] <= 0 or camera["height"] <= 0:
        raise DataError(f"{where}: camera {cid} is {camera['width']}x{camera['height']}: sizes must be positive")
    if not np.isfinite(params).all():
        raise DataError(f"{where}: camera {cid} has non-finite parameters {params.tolist()}")
    fx, fy, _, _ = intrinsics(camera)
    if not (fx > 0 and fy > 0):
        raise DataError(f"{where}: camera {cid}'s focal length must be positive, got fx={fx:g} fy={fy:g}")
    check_distortion(dict(camera, id=cid), where)


def model_name(model, where, cid):
    """The name of a camera model given by name or binary id; unsupported ones are an error."""
    name = MODEL_NAMES.get(model) if isinstance(model, int) else model
    if name not in MODELS:
        shown = f"id {model} ({OTHER_MODELS.get(model, 'unknown')})" if isinstance(model, int) else repr(model)
        raise DataError(
            f"{where}: camera {cid} has camera model {shown}, which is not supported "
            f"(supported: {SUPPORTED}; undistort the images with COLMAP's image_undistorter "
            f"to get a PINHOLE model)"
        )
    return name


# ----------------------------------------------------------------------------- rotations
def rotation(qvec):
    """The rotation matrix of a unit quaternion (qw, qx, qy, qz), Hamilton's convention as COLMAP's."""
    w, x, y, z = qvec
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion(R):
    """The unit quaternion (qw, qx, qy, qz), qw >= 0, of a rotation matrix (Shepperd's method:
    divide by the largest of 4w^2, 4x^2, 4y^2, 4z^2, so nothing small is divided by)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    four = [1 + t, 1 + 2 * R[0, 0] - t, 1 + 2 * R[1, 1] - t, 1 + 2 * R[2, 2] - t]  # 4w^2, 4x^2, 4y^2, 4z^2
    i = int(np.argmax(four))
    s = 2.0 * math.sqrt(four[i])
    if i == 0:
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    q = np.array(q)
    return (q if q[0] >= 0 else -q) / np.linalg.norm(q)


def unit_quaternion(qvec, where, iid):
    """qvec normalised; norm 0 or non-finite is an error naming the image."""
    q = np.asarray(qvec, np.float64)
    n = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
    if not (n > 0 and math.isfinite(n)):
        raise DataError(
            f"{where}: image {iid} has quaternion {q.tolist()}, which is not a rotation "
            f"(norm {n:g}): the model is corrupt"
        )
    return q / n


def from_c2w(c2w):
    """COLMAP's (qvec, tvec) of an OpenGL camera-to-world matrix: the inverse of `poses`."""
    c2w = np.asarray(c2w, np.float64)
    R = c2w[:3, :3] * np.array([1.0, -1.0, -1.0])  # OpenGL (right, up, back) to COLMAP (right, down, forward)
    w2c = R.T
    return quaternion(w2c), -w2c @ c2w[:3, 3]


# ----------------------------------------------------------------------------- reading
class _Bytes:
    """A cursor over a binary file that reports running off its end as a DataError."""

    def __init__(self, path):
        self.path = path
        with open(path, "rb") as f:
            self.data = f.read()
        self.pos = 0

    def take(self, fmt, what):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            self.truncated(what)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype, count, what):
        dtype = np.dtype(dtype)
        if count > (len(self.data) - self.pos) // dtype.itemsize:
            self.truncated(what)
        out = np.frombuffer(self.data, dtype, count, self.pos).copy()
        self.pos += count * dtype.itemsize
        return out

    def records(self, kind):
        """Each record's name in messages, after the uint64 count that heads the file; nothing may follow the last."""
        (count,) = self.take("<Q", f"the {kind} count")
        for k in range(count):
            yield f"{kind} record {k + 1} of {count}"
        self.done()

    def cstring(self, what):
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            self.truncated(what)
        raw, self.pos = self.data[self.pos : end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise DataError(f"{self.path}: {what} is not UTF-8 text: the file is corrupt") from None

    def truncated(self, what):
        raise DataError(
            f"{self.path} is truncated: it ends ({len(self.data)} bytes) inside {what}: "
            f"the file was cut short, re-export the model"
        )

    def done(self):
        if self.pos != len(self.data):
            raise DataError(
                f"{self.path} has {len(self.data) - self.pos} bytes after its last record: "
                f"not a COLMAP model file, or a corrupt one"
            )


def _text_lines(path):
    """(line number, line) of a text file, comments and blank lines kept (images.txt needs its blanks)."""
    try:
        with open(path, encoding="utf-8") as f:
            return list(enumerate(f.read().splitlines(), 1))
    except UnicodeDecodeError:
        raise DataError(f"{path} is not UTF-8 text: is it a binary file named .txt?") from None


def _records(lines):
    """The lines that hold data: not blank, not comments."""
    return [(n, line.split()) for n, line in lines if line.strip() and not line.lstrip().startswith("#")]


def _numbers(path, n, fields, kinds, what):
    """fields converted by kinds (int or float, one a field); a non-number is an error naming the line."""
    try:
        return [kind(v) for kind, v in zip(kinds, fields)]
    except ValueError:
        raise DataError(f"{path}: line {n}: {what} holds a field that is not a number: {' '.join(fields)!r}") from None


def read_cameras(path):
    """{camera_id: dict(model=name, width, height, params=float64 array)} from cameras.bin/.txt."""
    cameras = {}
    if path.endswith(".bin"):
        f = _Bytes(path)
        for what in f.records("camera"):
            cid, mid, width, height = f.take("<iiQQ", what)
            name = model_name(mid, path, cid)
            params = f.array("<f8", len(MODELS[name][1]), what)
            cameras[cid] = dict(model=name, width=int(width), height=int(height), params=params)
            check_camera(cid, cameras[cid], path)
    else:
        for n, fields in _records(_text_lines(path)):
            if len(fields) < 4:
                raise DataError(
                    f"{path}: line {n} has {len(fields)} fields: a camera line is CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"
                )
            cid, _, width, height = _numbers(path, n, fields, (int, str, int, int), "the camera line")
            name = model_name(fields[1], path, cid)
            names = MODELS[name][1]
            if len(fields) != 4 + len(names):
                raise DataError(
                    f"{path}: line {n} has {len(fields)} fields: a {name} camera line has "
                    f"{4 + len(names)} (CAMERA_ID MODEL WIDTH HEIGHT {' '.join(names)})"
                )
            params = np.array(_numbers(path, n, fields[4:], [float] * len(names), "the camera line"))
            cameras[cid] = dict(model=name, width=width, height=height, params=params)
            check_camera(cid, cameras[cid], path)
    return cameras


def read_images(path):
    """{image_id: dict(qvec (unit), tvec, camera_id, name, xys [M, 2], point3D_ids int64 [M])} from
    images.bin/.txt."""
    images = {}

    def add(iid, qvec, tvec, cid, name, xys, ids, where):
        if iid in images:
            raise DataError(f"{where}: image id {iid} appears twice")
        if not np.isfinite(tvec).all():
            raise DataError(f"{where}: image {iid} ({name}) has a non-finite translation {tvec.tolist()}")
        images[iid] = dict(
            qvec=unit_quaternion(qvec, f"{where} ({name})", iid),
            tvec=tvec,
            camera_id=cid,
            name=name,
            xys=xys,
            point3D_ids=ids,
        )

    if path.endswith(".bin"):
        f = _Bytes(path)
        for what in f.records("image"):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = f.take("<i7di", what)
            name = f.cstring(what)
            (m,) = f.take("<Q", what)
            obs = f.array([("x", "<f8"), ("y", "<f8"), ("id", "<i8")], m, what)
            add(
                iid,
                np.array([qw, qx, qy, qz]),
                np.array([tx, ty, tz]),
                cid,
                name,
                np.stack([obs["x"], obs["y"]], -1),
                obs["id"].astype(np.int64),
                path,
            )
    else:
        lines = _text_lines(path)
        i = 0
        while i < len(lines):
            n, line = lines[i]
            i += 1
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 10:
                raise DataError(
                    f"{path}: line {n} has {len(fields)} fields: an image's first line has 10 "
                    f"(IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME; names cannot hold spaces)"
                )
            vals = _numbers(path, n, fields[:9], [int] + [float] * 7 + [int], "the image line")
            # the second line belongs to the image whatever it holds (COLMAP writes it even when empty)
            n2, line2 = lines[i] if i < len(lines) else (n + 1, "")
            i += 1
            pts = line2.split()
            if len(pts) % 3:
                raise DataError(
                    f"{path}: line {n2} has {len(pts)} fields: the POINTS2D line of image {vals[0]} "
                    f"holds (X Y POINT3D_ID) triples, a multiple of 3 (every image has two lines, "
                    f"the second empty where it has no 2D points)"
                )
            obs = _numbers(path, n2, pts, [float, float, int] * (len(pts) // 3), "the POINTS2D line")
            add(
                vals[0],
                np.array(vals[1:5]),
                np.array(vals[5:8]),
                vals[8],
                fields[9],
                np.array(obs[0::3] + obs[1::3], np.float64).reshape(2, -1).T.copy(),
                np.array(obs[2::3], np.int64),
                f"{path}: line {n}",
            )
    return images


def read_points(path):
    """dict(ids int64 [P], xyz float64 [P, 3], rgb uint8 [P, 3], error float64 [P], track: P int64
    arrays [L, 2] of (image_id, point2D_idx)) from points3D.bin/.txt, in the file's order."""
    ids, xyz, rgb, err, track = [], [], [], [], []
    if path.endswith(".bin"):
        f = _Bytes(path)
        for what in f.records("point"):
            pid, x, y, z, r, g, b, e, length = f.take("<Q3d3BdQ", what)
            ids.append(pid), xyz.append((x, y, z)), rgb.append((r, g, b)), err.append(e)
            track.append(f.array("<i4", 2 * length, what).astype(np.int64).reshape(-1, 2))
    else:
        for n, fields in _records(_text_lines(path)):
            if len(fields) < 8 or len(fields) % 2:
                raise DataError(
                    f"{path}: line {n} has {len(fields)} fields: a point line is POINT3D_ID X Y Z "
                    f"R G B ERROR then (IMAGE_ID POINT2D_IDX) pairs, an even number >= 8"
                )
            v = _numbers(
                path, n, fields, [int] + [float] * 3 + [int] * 3 + [float] + [int] * (len(fields) - 8), "the point line"
            )
            if not all(0 <= c <= 255 for c in v[4:7]):
                raise DataError(f"{path}: line {n}: point {v[0]}'s colour {v[4:7]} is not 8-bit")
            ids.append(v[0]), xyz.append(v[1:4]), rgb.append(v[4:7]), err.append(v[7])
            track.append(np.array(v[8:], np.int64).reshape(-1, 2))
    xyz = np.array(xyz, np.float64).reshape(-1, 3)
    if not np.isfinite(xyz).all():
        raise DataError(f"{path}: point {ids[int(np.argmax(~np.isfinite(xyz).all(1)))]} has a non-finite position")
    return dict(
        ids=np.array(ids, np.int64),
        xyz=xyz,
        rgb=np.array(rgb, np.uint8).reshape(-1, 3),
        error=np.array(err, np.float64),
        track=track,
    )


def model_files(folder):
    """The paths of cameras, images and points3D in folder: .bin where it exists, else .txt."""
    paths = []
    for name in ("cameras", "images", "points3D"):
        for ext in (".bin", ".txt"):
            if os.path.isfile(os.path.join(folder, name + ext)):
                paths.append(os.path.join(folder, name + ext))
                break
        else:
            raise DataError(
                f"{os.path.join(folder, name)}.bin (or .txt) not found: a COLMAP sparse model "
                f"needs cameras, images and points3D"
            )
    return paths


def read_model(folder):
    """(cameras, images, points) of the model in folder (see read_cameras, read_images,
    read_points), checked; every image's camera must exist."""
    cam_path, img_path, pts_path = model_files(folder)
    cameras, images, points = read_cameras(cam_path), read_images(img_path), read_points(pts_path)
    for iid, im in images.items():
        if im["camera_id"] not in cameras:
            raise DataError(
                f"{img_path}: image {iid} ({im['name']}) has camera_id {im['camera_id']}, but "
                f"{cam_path} has no such camera (it has {sorted(cameras)})"
            )
    return cameras, images, points


# ----------------------------------------------------------------------------- poses and bounds
def by_name(images):
    """Image ids ordered by their names (sorted as strings)."""
    return sorted(images, key=lambda iid: images[iid]["name"])


def poses(images, ids=None, where="images"):
    """OpenGL camera-to-world [N, 4, 4] float64 of the images ids (default: by name) in
    COLMAP's world frame: [R^T | -R^T t] of the normalised quaternion, y and z columns negated."""
    ids = by_name(images) if ids is None else ids
    out = np.tile(np.eye(4), (len(ids), 1, 1))
    for n, iid in enumerate(ids):
        R = rotation(unit_quaternion(images[iid]["qvec"], where, iid))
        out[n, :3, :3] = R.T * np.array([1.0, -1.0, -1.0])  # COLMAP (right, down, forward) to OpenGL
        out[n, :3, 3] = -R.T @ np.asarray(images[iid]["tvec"], np.float64)
    return out


def bounds(images, points, ids=None, where="points3D"):
    """(near, far) [N, 2] float64 of the images ids (default: by name): the 0.1 and 99.9
    percentiles of the depths z = (R x + t)_z of the points whose tracks name the image (track
    entries of images not in `images` are ignored; depths <= 0 left out); an image seeing none
    takes them over all points in front of it."""
    ids = by_name(images) if ids is None else ids
    xyz = points["xyz"]
    lengths = np.array([len(t) for t in points["track"]], np.int64)
    obs_img = np.concatenate([t[:, 0] for t in points["track"]]) if len(lengths) else np.zeros(0, np.int64)
    obs_pt = np.repeat(np.arange(len(xyz)), lengths)
    order = np.argsort(obs_img, kind="stable")
    obs_img, obs_pt = obs_img[order], obs_pt[order]
    out = np.zeros((len(ids), 2))
    for n, iid in enumerate(ids):
        im = images[iid]
        R = rotation(unit_quaternion(im["qvec"], where, iid))
        lo, hi = np.searchsorted(obs_img, iid, "left"), np.searchsorted(obs_img, iid, "right")
        z = xyz[obs_pt[lo:hi]] @ R[2] + im["tvec"][2]
        z = z[z > 0]
        if not len(z):  # seen by no point of the model: every point in front of it
            z = xyz @ R[2] + im["tvec"][2]
            z = z[z > 0]
        if not len(z):
            raise DataError(
                f"{where}: no 3D point lies in front of image {iid} ({im['name']}): its near and far bounds are unknown"
            )
        out[n] = np.percentile(z, 0.1), np.percentile(z, 99.9)
    return out


def models(scene_dir):
    """{folder: the number of images it registers} of the models in scene_dir/sparse/<n>/ (COLMAP's mapper
    writes one a part of the scene it could not join to the rest), else of scene_dir/sparse itself; None
    for a model that is the only one (nothing to choose: its images are not read to be counted)."""
    if not os.path.isdir(scene_dir):
        raise DataError(f"scene directory {scene_dir!r} not found")
    sparse = os.path.join(scene_dir, "sparse")
    numbered = sorted((int(n), n) for n in os.listdir(sparse) if n.isdigit()) if os.path.isdir(sparse) else []
    for folders in ([os.path.join(sparse, n) for _, n in numbered], [sparse]):
        found = [f for f in folders if any(os.path.isfile(os.path.join(f, f"cameras.{ext}")) for ext in ("bin", "txt"))]
        if len(found) == 1:
            return {found[0]: None}
        if found:
            return {f: len(read_images(model_files(f)[1])) for f in found}
    return {}


def find_model(scene_dir):
    """The model of models(scene_dir) that registers the most images (the first of those that tie)."""
    found = models(scene_dir)
    if found:
        return max(found, key=found.get)
    raise DataError(
        f"no COLMAP model in {scene_dir}: expected {os.path.join(scene_dir, 'sparse', '0')}/"
        f"cameras.bin (or .txt), images and points3D, or the same in {os.path.join(scene_dir, 'sparse')}"
    )


def model_choice(scene_dir):
    """Which model find_model reads, and why, where the scene has several ("" where it has one)."""
    found = models(scene_dir)
    if len(found) < 2:
        return ""
    chosen = max(found, key=found.get)  # find_model's
    others = ", ".join(f"sparse/{os.path.basename(f)} {n}" for f, n in found.items() if f != chosen)
    return f" (sparse/{os.path.basename(chosen)} read, the model of the most images: {found[chosen]}; {others})"


def read(scene_dir):
    """The whole scene, images ordered by name: poses [N, 4, 4] (OpenGL camera-to-world,
    COLMAP's world, not normalised), bounds [N, 2] (near, far), intrinsics [N, 4] (fx, fy, cx,
    cy), distortion [N, 5] (k1, k2, p1, p2, k3) or, fisheyes, [N, 4] (k1, k2, k3, k4), sizes [N, 2]
    int64 (height, width), names (as the model gives them), files (image paths), image_ids, camera_ids,
    model (the model folder), n_points. Pixels are not read: that each image is its camera's size is the
    caller's to check (read_image does)."""
    folder = find_model(scene_dir)
    cameras, images, points = read_model(folder)
    _, img_path, pts_path = model_files(folder)
    if not images:
        raise DataError(f"{img_path} holds no images")
    ids = by_name(images)
    root = os.path.abspath(os.path.join(scene_dir, "images"))
    files = []
    for iid in ids:
        name = images[iid]["name"]
        fname = os.path.abspath(os.path.join(root, name))
        if os.path.commonpath([root, fname]) != root:
            raise DataError(f"{img_path}: image {iid}'s name {name!r} points outside {root}")
        if not os.path.isfile(fname):
            raise DataError(f"{fname} not found: {img_path} names image {iid} {name!r}, which is not in {root}")
        files.append(fname)
    if len(set(files)) != len(files):
        raise DataError(f"{img_path} names one image file twice")
    cams = [cameras[images[iid]["camera_id"]] for iid in ids]
    fish = [c["model"] in FISHEYES for c in cams]
    if any(fish) and not all(fish):
        a, b = (images[ids[fish.index(f)]]["camera_id"] for f in (True, False))
        raise DataError(
            f"{model_files(folder)[0]}: camera {a} is a fisheye ({cameras[a]['model']}) and camera {b} is not "
            f"({cameras[b]['model']}): one capture's cameras are all fisheyes or none"
        )
    return {
        "poses": poses(images, ids, img_path),
        "bounds": bounds(images, points, ids, pts_path),
        "intrinsics": np.array([intrinsics(c) for c in cams], np.float64),
        "distortion": np.array([distortion(c) for c in cams], np.float64),
        "sizes": np.array([(c["height"], c["width"]) for c in cams], np.int64),
        "names": [images[iid]["name"] for iid in ids],
        "files": files,
        "image_ids": np.array(ids, np.int64),
        "camera_ids": np.array([images[iid]["camera_id"] for iid in ids], np.int64),
        "model": folder,
        "n_points": len(points["xyz"]),
    }


# ----------------------------------------------------------------------------- the capture, as nerf_single.py reads it
def cameras(scene_dir, spherical=False):
    """The capture's cameras from its model alone (no image is decoded), images ordered by name,
    normalised as an LLFF capture is (llff.normalise: positions and bounds scaled so that the least
    near bound is 1/0.75, then recentred on the average pose; then llff.spherify where spherical,
    for cameras that look around an object): poses [N, 4, 4] (OpenGL camera-to-world) and bounds
    [N, 2], float64; scale and c2w_avg (the similarity before spherify: a point x of COLMAP's world
    is inv(c2w_avg) @ (scale * x) after it); names and files; intrinsics [N, 4] (fx, fy, cx, cy in
    pixels of the model's image sizes), dist [N, 5] or [N, 4] (read's distortion) and sizes [N, 2] (height,
    width); ndc, the scene's NDC projection scale (2 fx / width, 2 fy / height): the median over
    the views, one projection for a capture whose views may each have their own camera."""
    scene = read(scene_dir)
    try:
        poses, bounds, scale, c2w_avg = llff.normalise(scene["poses"], scene["bounds"])
        poses, bounds = llff.spherify(poses, bounds) if spherical else (poses, bounds)
    except DataError as e:
        raise DataError(f"{model_files(scene['model'])[1]}: {e}") from None
    k, sizes = scene["intrinsics"], scene["sizes"]
    ndc = np.median(2.0 * k[:, :2] / sizes[:, ::-1], axis=0)
    return {
        "poses": poses,
        "bounds": bounds,
        "scale": scale,
        "c2w_avg": c2w_avg,
        "names": scene["names"],
        "files": scene["files"],
        "intrinsics": k,
        "dist": scene["distortion"],
        "sizes": sizes,
        "ndc": (float(ndc[0]), float(ndc[1])),
    }


def read_image(fname, height, width):
    """An image's straight-alpha RGBA float32 [H, W, 4] in [0, 1] (read_rgba), which must be its
    camera's size."""
    img = read_rgba(fname)
    if img.shape[:2] != (height, width):
        raise DataError(
            f"{fname} is {img.shape[1]}x{img.shape[0]} but its camera is {width}x{height}: are these "
            f"downscaled copies of the images the model was made from?"
        )
    return img


def load(scene_dir, split, res=0, skip=1, spherical=False, background=0.0):
    """Every skip-th view of a split (llff.splits of the views ordered by name: test every 8th from
    view 0, val the 4th after each, train the rest) at the common width `res` (0: the narrowest
    view's width), in the form every reader's load gives (data/__init__.py): images [N, H, W, 3]
    from images/<name> (straight alpha composited on the background, as a Blender scene's is: a
    capture with its background removed keeps it; ones for photographs), each area-averaged as it is
    read (data.shrink) to res x H, H the narrowest view's height at that width, with its intrinsics;
    poses float32 (cameras' normalisation); dist [N, 5] or [N, 4], or None where the split's views are
    pinholes (lens.bends); cameras' ndc; no depths. Views whose heights at the common width differ by more than
    a pixel (several aspect ratios) are refused. Only the split's images are decoded."""
    if split not in llff.SPLITS:
        raise ValueError(f"split must be one of {llff.SPLITS}, got {split!r}")
    if not isinstance(skip, (int, np.integer)) or skip < 1:
        raise ValueError(f"skip must be an integer >= 1, got {skip!r}")
    cams = cameras(scene_dir, spherical)
    files, (heights, widths) = cams["files"], cams["sizes"].T
    where = model_files(find_model(scene_dir))[1]
    try:
        idx = llff.splits(len(files))[split][::skip]
    except DataError as e:
        raise DataError(f"{where}: {e}") from None
    if len(idx) == 0:
        raise DataError(f"{where}: the {split} split of {len(files)} views is empty (view 4 is the first val view)")
    narrow = int(np.argmin(widths))
    width = res or int(widths[narrow])
    if width > widths[narrow]:
        raise DataError(f"res={width} is larger than {files[narrow]}'s width {widths[narrow]}: no upsampling")
    tall = heights * width / widths  # every view's height at the common width
    lo, hi = int(np.argmin(tall)), int(np.argmax(tall))
    if tall[hi] - tall[lo] > 1.0:
        raise DataError(
            f"{files[lo]} is {widths[lo]}x{heights[lo]} but {files[hi]} is {widths[hi]}x{heights[hi]}: views "
            f"of different aspect ratios are not supported: one aspect ratio per capture"
        )
    height = int(round(heights[narrow] * width / widths[narrow]))
    images = [shrink(torch.from_numpy(read_image(files[i], heights[i], widths[i])), height, width) for i in idx]
    x = composite(torch.stack(images), background)
    intrinsics = [scaled(cams["intrinsics"][i], widths[i], heights[i], width, height) for i in idx]
    dist = cams["dist"][idx]
    return (
        x[..., :3].contiguous(),
        x[..., 3].contiguous(),
        torch.from_numpy(cams["poses"][idx].astype(np.float32)),
        (
            height,
            width,
            torch.tensor(intrinsics, dtype=torch.float64),
            torch.from_numpy(dist) if lens.bends(dist) else None,
            cams["ndc"],
        ),
        None,
    )


# ----------------------------------------------------------------------------- writing
def _points2d(im):
    xys = np.asarray(im.get("xys", np.zeros((0, 2))), np.float64).reshape(-1, 2)
    ids = np.asarray(im.get("point3D_ids", np.full(len(xys), NO_POINT)), np.int64).reshape(-1)
    if len(ids) != len(xys):
        raise ValueError(f"image {im['name']}: {len(xys)} xys but {len(ids)} point3D_ids")
    return xys, ids


def _points_fields(points):
    xyz = np.asarray(points["xyz"], np.float64).reshape(-1, 3)
    n = len(xyz)
    ids = np.asarray(points.get("ids", np.arange(1, n + 1)), np.int64)
    rgb = np.asarray(points.get("rgb", np.zeros((n, 3))), np.uint8).reshape(-1, 3)
    err = np.asarray(points.get("error", np.zeros(n)), np.float64)
    track = [np.asarray(t, np.int64).reshape(-1, 2) for t in points.get("track", [np.zeros((0, 2))] * n)]
    return ids, xyz, rgb, err, track


def write_model(folder, cameras, images, points, binary):
    """cameras.{bin,txt}, images and points3D of the structures read_model returns, in
    COLMAP's layouts (floats in text as Python's repr: read back bit for bit). images may
    leave out xys/point3D_ids (no 2D points) and points ids (1..P), rgb (0), error (0) and
    track (empty). Makes folder."""
    os.makedirs(folder, exist_ok=True)
    ids, xyz, rgb, err, track = _points_fields(points)
    r = lambda v: repr(float(v))
    if binary:
        out = [struct.pack("<Q", len(cameras))]
        for cid, c in cameras.items():
            out.append(struct.pack("<iiQQ", cid, MODELS[c["model"]][0], c["width"], c["height"]))
            out.append(np.asarray(c["params"], "<f8").tobytes())
        with open(os.path.join(folder, "cameras.bin"), "wb") as f:
            f.write(b"".join(out))
        out = [struct.pack("<Q", len(images))]
        for iid, im in images.items():
            xys, pids = _points2d(im)
            out.append(struct.pack("<i7di", iid, *map(float, im["qvec"]), *map(float, im["tvec"]), im["camera_id"]))
            out.append(im["name"].encode("utf-8") + b"\0" + struct.pack("<Q", len(xys)))
            obs = np.zeros(len(xys), [("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
            obs["x"], obs["y"], obs["id"] = xys[:, 0], xys[:, 1], pids
            out.append(obs.tobytes())
        with open(os.path.join(folder, "images.bin"), "wb") as f:
            f.write(b"".join(out))
        out = [struct.pack("<Q", len(xyz))]
        for k in range(len(xyz)):
            out.append(struct.pack("<Q3d3BdQ", ids[k], *xyz[k], *rgb[k].tolist(), err[k], len(track[k])))
            out.append(track[k].astype("<i4").tobytes())
        with open(os.path.join(folder, "points3D.bin"), "wb") as f:
            f.write(b"".join(out))
        return
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cameras)}",
    ]
    lines += [
        " ".join([str(cid), c["model"], str(c["width"]), str(c["height"])] + [r(v) for v in c["params"]])
        for cid, c in cameras.items()
    ]
    with open(os.path.join(folder, "cameras.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(images)}",
    ]
    for iid, im in images.items():
        xys, pids = _points2d(im)
        lines.append(
            " ".join(
                [str(iid)]
                + [r(v) for v in im["qvec"]]
                + [r(v) for v in im["tvec"]]
                + [str(im["camera_id"]), im["name"]]
            )
        )
        lines.append(" ".join(f"{r(x)} {r(y)} {p}" for (x, y), p in zip(xys, pids.tolist())))
    with open(os.path.join(folder, "images.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(xyz)}",
    ]
    for k in range(len(xyz)):
        lines.append(
            " ".join(
                [str(ids[k])]
                + [r(v) for v in xyz[k]]
                + [str(c) for c in rgb[k].tolist()]
                + [r(err[k])]
                + [str(v) for v in track[k].reshape(-1).tolist()]
            )
        )
    with open(os.path.join(folder, "points3D.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")


@script
def main(argv=None):
    args = scene_parser(__doc__).parse_args(argv)
    scene = read(args.scene_dir)
    files = model_files(scene["model"])
    print(f"model {scene['model']}: {', '.join(os.path.basename(f) for f in files)}")
    for cid, c in sorted(read_cameras(files[0]).items()):
        names = MODELS[c["model"]][1]
        used = int((scene["camera_ids"] == cid).sum())
        print(
            f"camera {cid}: {c['model']} {c['width']}x{c['height']}, "
            + " ".join(f"{n}={float(v):.6g}" for n, v in zip(names, c["params"]))
            + f" ({used} images)"
        )
    for fname, (h, w) in zip(scene["files"], scene["sizes"]):  # read() leaves the pixels to its caller
        read_image(fname, int(h), int(w))
    b = scene["bounds"]
    print(
        f"{len(scene['files'])} images (first {os.path.basename(scene['files'][0])}), {scene['n_points']} "
        f"points; near {b[:, 0].min():.4g} .. {b[:, 0].max():.4g}, far {b[:, 1].min():.4g} .. {b[:, 1].max():.4g}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
