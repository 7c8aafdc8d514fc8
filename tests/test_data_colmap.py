"""data/colmap.py: COLMAP models written from known cameras read back exactly, in text and
binary; poses, bounds and the distortion model against independent computations; each bad
input a DataError naming its file; the juicebox capture's LLFF poses through a COLMAP model; and
the built-in COLMAP scene read back as the program reads it (cameras, load), its images rendered
through the lens."""

import os
import re
import shutil

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from conftest import JUICEBOX, distort, needs_juicebox
from data import DataError, colmap, lens, llff, scenes
from data.builtin import prepare

# id: (model, width, height, params): every supported model, ids not contiguous
CAMERAS = {
    1: ("SIMPLE_PINHOLE", 40, 30, [35.0, 20.0, 15.0]),
    2: ("PINHOLE", 32, 24, [30.5, 29.25, 16.5, 11.75]),
    3: ("SIMPLE_RADIAL", 48, 32, [40.0, 24.25, 16.0, -0.08]),
    5: ("RADIAL", 36, 36, [33.0, 18.0, 17.5, 0.05, -0.01]),
    8: ("OPENCV", 44, 28, [38.0, 37.0, 22.5, 13.5, -0.1, 0.02, 0.001, -0.002]),
}
# image id: (name, camera id); names sort as strings: img10 before img9
IMAGES = {
    4: ("img9.png", 1),
    2: ("img10.png", 2),
    7: ("a.png", 3),
    11: ("b/c.png", 5),
    3: ("d.png", 8),
    9: ("e.png", 2),
    6: ("unseen.png", 1),  # in no point's track: its bounds fall back to all points in front of it
}


def rodrigues(q):
    """The rotation of a unit quaternion as an angle about an axis (Rodrigues' formula): a
    route to the matrix other than the quaternion formula colmap.rotation uses."""
    q = np.asarray(q, np.float64) / np.linalg.norm(q)
    angle = 2 * np.arctan2(np.linalg.norm(q[1:]), q[0])
    axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-300)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def look_at(centre, target, roll):
    """OpenGL camera-to-world (x right, y up, z back) at centre facing target, rolled by `roll` radians."""
    back = (centre - target) / np.linalg.norm(centre - target)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    c, s = np.cos(roll), np.sin(roll)
    right, up = c * right + s * up, -s * right + c * up
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, up, back], 1)
    c2w[:3, 3] = centre
    return c2w


def known_model(seed=0, n_points=300):
    """(cameras, images, points, c2w {image id: OpenGL c2w}, w2c {image id: (R, t)}) of cameras on
    a circle of radius 6 facing a ball of radius 1 of random points, each point seen by a random
    few images (never by `unseen.png`), the rotations given by quaternions (one of them not unit)."""
    rng = np.random.default_rng(seed)
    cameras = {cid: dict(model=m, width=w, height=h, params=np.array(p)) for cid, (m, w, h, p) in CAMERAS.items()}
    images, c2w, w2c = {}, {}, {}
    for n, (iid, (name, cid)) in enumerate(IMAGES.items()):
        angle = 2 * np.pi * n / len(IMAGES)
        centre = np.array([6 * np.cos(angle), 6 * np.sin(angle), rng.uniform(-1, 2)])
        c2w[iid] = look_at(centre, rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.5, 0.5))
        R = (c2w[iid][:3, :3] * [1, -1, -1]).T  # world to COLMAP's camera (x right, y down, z forward)
        q = colmap.quaternion(R) * (2.5 if iid == 9 else 1.0)
        np.testing.assert_allclose(rodrigues(q), R, atol=1e-14)
        w2c[iid] = (R, -R @ centre)
        images[iid] = dict(qvec=q, tvec=-R @ centre, camera_id=cid, name=name)
    xyz = rng.normal(size=(n_points, 3))
    xyz *= (rng.uniform(0, 1, n_points) ** (1 / 3) / np.linalg.norm(xyz, axis=1))[:, None]
    seen = [iid for iid, (name, _) in IMAGES.items() if name != "unseen.png"]
    tracks = [rng.choice(seen, size=rng.integers(1, 5), replace=False) for _ in range(n_points)]
    obs = {iid: [] for iid in images}  # image id: [(x, y, point3D_id)]
    track = []
    for k, t in enumerate(tracks):
        track.append(np.array([(iid, len(obs[iid])) for iid in t], np.int64))
        for iid in t:
            obs[iid].append((rng.uniform(0, 30), rng.uniform(0, 20), 100 + 3 * k))
    for iid, im in images.items():
        o = obs[iid] + [(1.5, 2.5, -1)]  # a 2D point without a 3D point
        im["xys"] = np.array([(x, y) for x, y, _ in o])
        im["point3D_ids"] = np.array([p for _, _, p in o], np.int64)
    points = dict(
        ids=100 + 3 * np.arange(n_points),
        xyz=xyz,
        rgb=rng.integers(0, 256, (n_points, 3)).astype(np.uint8),
        error=rng.uniform(0, 2, n_points),
        track=track,
    )
    return cameras, images, points, c2w, w2c


def write_scene(root, binary, model=None, sparse=("sparse", "0")):
    """A scene folder: the model in root/sparse/0 and black images of each camera's size."""
    cameras, images, points, c2w, w2c = model or known_model()
    colmap.write_model(os.path.join(root, *sparse), cameras, images, points, binary)
    for im in images.values():
        cam = cameras.get(im["camera_id"], dict(width=8, height=8))
        fname = os.path.join(root, "images", im["name"])
        os.makedirs(os.path.dirname(fname), exist_ok=True)
        imageio.imwrite(fname, np.zeros((cam["height"], cam["width"], 3), np.uint8))
    return os.path.join(root, *sparse)


# ----------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("binary", [False, True])
def test_model_round_trip(tmp_path, binary):
    cameras, images, points, _, _ = model = known_model()
    folder = write_scene(str(tmp_path), binary, model)
    ext = ".bin" if binary else ".txt"
    assert sorted(os.listdir(folder)) == [f"cameras{ext}", f"images{ext}", f"points3D{ext}"]
    cams, ims, pts = colmap.read_model(folder)
    assert list(cams) == list(cameras) and list(ims) == list(images)
    for cid, c in cameras.items():
        assert (cams[cid]["model"], cams[cid]["width"], cams[cid]["height"]) == (c["model"], c["width"], c["height"])
        assert np.array_equal(cams[cid]["params"], c["params"])
    for iid, im in images.items():
        got = ims[iid]
        assert (got["name"], got["camera_id"]) == (im["name"], im["camera_id"])
        np.testing.assert_allclose(got["qvec"], im["qvec"] / np.linalg.norm(im["qvec"]), rtol=0, atol=1e-15)
        assert np.array_equal(got["tvec"], im["tvec"])
        assert np.array_equal(got["xys"], im["xys"]) and np.array_equal(got["point3D_ids"], im["point3D_ids"])
    for key in ("ids", "xyz", "rgb", "error"):
        assert np.array_equal(pts[key], points[key]) and pts[key].dtype == np.asarray(points[key]).dtype, key
    assert all(np.array_equal(a, b) for a, b in zip(pts["track"], points["track"]))
    assert len(pts["track"]) == len(points["track"])


def test_read_recovers_the_known_cameras_and_text_equals_binary(tmp_path):
    model = known_model()
    cameras, images, points, c2w, _ = model
    scenes = {
        b: colmap.read(os.path.dirname(os.path.dirname(write_scene(str(tmp_path / str(b)), b, model))))
        for b in (False, True)
    }
    s = scenes[False]
    ids = sorted(images, key=lambda i: images[i]["name"])
    assert ids[:2] == [7, 11] and [images[i]["name"] for i in ids][4:6] == ["img10.png", "img9.png"]
    assert s["image_ids"].tolist() == ids
    assert [os.path.relpath(f, tmp_path / "False" / "images") for f in s["files"]] == [images[i]["name"] for i in ids]
    assert s["poses"].dtype == np.float64 and s["poses"].shape == (len(ids), 4, 4)
    np.testing.assert_allclose(s["poses"], np.stack([c2w[i] for i in ids]), rtol=0, atol=1e-9)
    expected_k = {
        1: (35, 35, 20, 15),
        2: (30.5, 29.25, 16.5, 11.75),
        3: (40, 40, 24.25, 16),
        5: (33, 33, 18, 17.5),
        8: (38, 37, 22.5, 13.5),
    }
    expected_d = {
        1: (0,) * 5,
        2: (0,) * 5,
        3: (-0.08, 0, 0, 0, 0),
        5: (0.05, -0.01, 0, 0, 0),
        8: (-0.1, 0.02, 0.001, -0.002, 0),
    }
    cids = [images[i]["camera_id"] for i in ids]
    assert s["camera_ids"].tolist() == cids
    assert np.array_equal(s["intrinsics"], np.array([expected_k[c] for c in cids], np.float64))
    assert np.array_equal(s["distortion"], np.array([expected_d[c] for c in cids], np.float64))
    assert s["sizes"].tolist() == [[CAMERAS[c][2], CAMERAS[c][1]] for c in cids]
    assert s["n_points"] == 300
    b = scenes[True]
    for key in ("poses", "bounds", "intrinsics", "distortion", "sizes", "image_ids", "camera_ids"):
        assert np.array_equal(s[key], b[key]), key
        assert s[key].dtype == b[key].dtype
    # COLMAP's camera axes: a point (u, v, d) in COLMAP's camera frame is (u, -v, -d) in OpenGL's
    for n, iid in enumerate(ids):
        R, t = colmap.rotation(images[iid]["qvec"] / np.linalg.norm(images[iid]["qvec"])), images[iid]["tvec"]
        p = np.array([0.3, -0.7, 4.0])
        world = R.T @ (p - t)
        np.testing.assert_allclose(s["poses"][n] @ [p[0], -p[1], -p[2], 1.0], [*world, 1.0], atol=1e-12)


def test_sparse_without_0_and_main(tmp_path, capsys):
    write_scene(str(tmp_path), True, sparse=("sparse",))
    assert colmap.read(str(tmp_path))["model"] == os.path.join(str(tmp_path), "sparse")
    assert colmap.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "camera 8: OPENCV 44x28" in out and "7 images" in out and "300 points" in out
    shutil.rmtree(tmp_path / "sparse")
    assert colmap.main([str(tmp_path)]) == 2
    assert "no COLMAP model" in capsys.readouterr().err


def test_quaternion_convention():
    # Hamilton's (qw, qx, qy, qz), as COLMAP's: 90 degrees about z takes x to y
    c = np.sqrt(0.5)
    np.testing.assert_allclose(colmap.rotation([c, 0, 0, c]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(50, 4)):
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(colmap.rotation(q), rodrigues(q), atol=1e-14)
        back = colmap.quaternion(rodrigues(q))
        np.testing.assert_allclose(back, q * np.sign(q[0]), atol=1e-14)  # qw >= 0


# ----------------------------------------------------------------------------- bounds
def test_bounds_against_depths_computed_here():
    cameras, images, points, _, w2c = known_model()
    behind = 2.0 * w2c[3][0].T @ -w2c[3][1]  # twice as far out as camera 3, so behind it
    points["xyz"] = np.vstack([points["xyz"], behind])
    points["track"].append(np.array([[3, 99]]))
    ids = sorted(images, key=lambda i: images[i]["name"])
    got = colmap.bounds(images, points)
    for n, iid in enumerate(ids):
        R, t = w2c[iid]
        seen = [k for k, tr in enumerate(points["track"]) if iid in tr[:, 0]]
        z = np.array([(R @ points["xyz"][k] + t)[2] for k in seen])
        if iid == 3:
            assert (z <= 0).sum() == 1  # the point behind it, left out
        if not seen:  # unseen.png: all points in front of it
            z = (points["xyz"] @ R.T + t)[:, 2]
        z = z[z > 0]
        want = [np.percentile(z, 0.1), np.percentile(z, 99.9)]
        np.testing.assert_allclose(got[n], want, rtol=1e-12)
        assert 4.5 < want[0] < want[1] < 9
    # the ids argument orders them
    assert np.array_equal(colmap.bounds(images, points, ids[::-1]), got[::-1])


# ----------------------------------------------------------------------------- distortion
def undistort(xd, yd, k):
    """data/lens.py's undistort on float64 arrays, every point found."""
    xu, yu, ok = lens.undistort(torch.from_numpy(xd), torch.from_numpy(yd), torch.tensor(k, dtype=torch.float64))
    assert ok.all()
    return xu.numpy(), yu.numpy()


def test_distort_undistort_inverse_over_each_image():
    for model, w, h, params in CAMERAS.values():
        cam = dict(model=model, width=w, height=h, params=np.array(params))
        fx, fy, cx, cy = colmap.intrinsics(cam)
        k = colmap.distortion(cam)
        u, v = np.meshgrid(np.linspace(0, w, 41), np.linspace(0, h, 29))  # pixel edges: the corners included
        xd, yd = (u - cx) / fx, (v - cy) / fy
        x, y = undistort(xd, yd, k)
        x2, y2 = distort(x, y, k)
        assert max(np.abs(x2 - xd).max(), np.abs(y2 - yd).max()) <= 1e-10, model
        xa, ya = undistort(*distort(xd, yd, k), k)
        assert max(np.abs(xa - xd).max(), np.abs(ya - yd).max()) <= 1e-10, model
        if any(k):
            assert np.abs(x - xd).max() > 1e-4, model  # the distortion does something
    # stronger distortions, each term alone and together
    xd, yd = np.meshgrid(np.linspace(-0.6, 0.6, 33), np.linspace(-0.45, 0.45, 25))  # each k folds nowhere there
    for k in [
        (-0.25, 0.05, 0, 0, 0),
        (0.2, 0, 0, 0, 0),
        (0, 0, 0.01, 0, 0),
        (0, 0, 0, -0.01, 0),
        (-0.2, 0.03, 0.004, -0.003, -0.005),
    ]:
        x, y = undistort(xd, yd, k)
        x2, y2 = distort(x, y, k)
        assert max(np.abs(x2 - xd).max(), np.abs(y2 - yd).max()) <= 1e-10, k


def test_distort_formula_and_zero_is_identity():
    k = (0.1, -0.02, 0.003, -0.004, 0.005)
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    got = lens.distort(x, y, torch.tensor(k, dtype=torch.float64))
    np.testing.assert_allclose([v.item() for v in got], distort(0.3, -0.2, k), rtol=1e-15)
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=100), rng.normal(size=100)
    x[:3], y[:3] = -0.0, [0.0, -0.0, 1e-310]
    a, b = undistort(x, y, (0.0, 0.0, 0.0, 0.0, 0.0))
    assert a.tobytes() == x.tobytes() and b.tobytes() == y.tobytes()


def folding_camera(**kw):
    base = dict(model="SIMPLE_RADIAL", width=40, height=30, params=np.array([20.0, 20.0, 15.0, -0.5]))
    return dict(base, **kw)


def test_folding_distortions_are_refused_and_strong_ones_kept():
    # r (1 - 0.5 r^2) peaks at r = 0.816 (radius 0.544) before the corner's radius 1.25
    with pytest.raises(DataError, match=r"where.txt: camera \? \(SIMPLE_RADIAL.*folds the image.*stops growing"):
        colmap.check_distortion(folding_camera(), "where.txt")
    # the same lens is fine on a narrower image: corner radius 0.5 < 0.544
    colmap.check_distortion(folding_camera(params=np.array([50.0, 20.0, 15.0, -0.5])), "where.txt")
    # k2 > 0 makes it grow again, but too late
    with pytest.raises(DataError, match="folds"):
        colmap.check_distortion(folding_camera(model="RADIAL", params=np.array([20.0, 20.0, 15.0, -0.5, 0.01])), "w")
    # tangential terms alone can fold: the Jacobian determinant turns negative within the image
    fold = dict(model="OPENCV", width=40, height=30, params=np.array([20.0, 20.0, 20.0, 15.0, 0, 0, 0.6, 0.0]))
    with pytest.raises(DataError, match=r"camera \?.*folds the image"):
        colmap.check_distortion(fold, "w")
    # r (1 - 0.1 r^2 + 0.005 r^4) grows throughout, but so slowly near r = 2.4 that p1 = -p2 = 0.01 folds it over
    # the corner (39, 0): Newton's method finds no undistorted point there where the lens is one to one
    flat = dict(fold, params=np.array([20.0, 20.0, 20.0, 15.0, -0.1, 0.005, 0.01, -0.01]))
    said = r"bends it more than Newton's method undoes: the undistorted position of 1 of 1271 points of the image"
    with pytest.raises(
        DataError, match=rf"camera \?.*folds the image, or {said} is not found \(the first at pixel \(39, 0\)"
    ):
        colmap.check_distortion(flat, "w")
    # on an image 10 px high every pixel edge is undone, but the fold lies within the disc that holds the image
    wide = dict(model="OPENCV", width=40, height=10, params=np.array([20.0, 20.0, 20.0, 5.0, -0.1, 0.01, -0.03, -0.04]))
    with pytest.raises(DataError, match=r"camera \?.*folds the image: the distortion's Jacobian determinant"):
        colmap.check_distortion(wide, "w")
    colmap.check_distortion(dict(flat, params=np.array([20.0, 20.0, 20.0, 15.0, -0.1, 0.005, 0, 0])), "w")
    colmap.check_distortion(dict(fold, params=np.array([20.0, 20.0, 20.0, 15.0, -0.05, 0, 0.005, -0.005])), "w")


# id: (model, width, height, params): COLMAP's fisheyes, for the cameras of CAMERAS; 1 and 2 become fisheyes of no
# distortion (an equidistant lens still)
FISHEYES = {
    1: ("OPENCV_FISHEYE", 40, 30, [35.0, 35.0, 20.0, 15.0, 0.0, 0.0, 0.0, 0.0]),
    2: ("OPENCV_FISHEYE", 32, 24, [30.5, 29.25, 16.5, 11.75, 0.0, 0.0, 0.0, 0.0]),
    3: ("SIMPLE_RADIAL_FISHEYE", 48, 32, [22.0, 24.25, 16.0, -0.02]),
    5: ("RADIAL_FISHEYE", 36, 36, [20.0, 18.0, 17.5, 0.01, -0.003]),
    8: ("OPENCV_FISHEYE", 44, 28, [21.0, 20.5, 22.5, 13.5, -0.01, 0.002, -0.0003, 0.00004]),
}


def test_fisheye_models_read_as_the_equidistant_lens_and_not_beside_others(tmp_path):
    """COLMAP's SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE and OPENCV_FISHEYE, in text and binary, read as
    data/lens.py's fisheye (k1, k2, k3, k4), the terms a model lacks 0, with their focal lengths; one camera
    that is not a fisheye among them is refused (a split's lenses are one model)."""
    model = known_model()
    for cid, (m, w, h, p) in FISHEYES.items():
        model[0][cid] = dict(model=m, width=w, height=h, params=np.array(p))
    expected_k = {1: (35, 35, 20, 15), 2: (30.5, 29.25, 16.5, 11.75), 3: (22, 22, 24.25, 16), 5: (20, 20, 18, 17.5),
                  8: (21, 20.5, 22.5, 13.5)}  # fmt: skip
    expected_d = {1: (0,) * 4, 2: (0,) * 4, 3: (-0.02, 0, 0, 0), 5: (0.01, -0.003, 0, 0),
                  8: (-0.01, 0.002, -0.0003, 0.00004)}  # fmt: skip
    for binary in (False, True):
        s = colmap.read(os.path.dirname(os.path.dirname(write_scene(str(tmp_path / str(binary)), binary, model))))
        cids = s["camera_ids"].tolist()
        assert np.array_equal(s["intrinsics"], np.array([expected_k[c] for c in cids], np.float64))
        assert np.array_equal(s["distortion"], np.array([expected_d[c] for c in cids], np.float64))
    model[0][1] = dict(model="SIMPLE_PINHOLE", width=40, height=30, params=np.array([35.0, 20.0, 15.0]))
    folder = write_scene(str(tmp_path / "mixed"), False, model)
    with pytest.raises(
        DataError,
        match=rf"{re.escape(os.path.join(folder, 'cameras.txt'))}: camera 3 is a fisheye \(SIMPLE_RADIAL_FISHEYE\) and "
        r"camera 1 is not \(SIMPLE_PINHOLE\): one capture's cameras are all fisheyes or none",
    ):
        colmap.read(str(tmp_path / "mixed"))


# ----------------------------------------------------------------------------- bad input
def test_zero_quaternion(tmp_path):
    for binary in (False, True):
        model = known_model()
        model[1][2]["qvec"] = np.zeros(4)
        folder = write_scene(str(tmp_path / str(binary)), binary, model)
        path = os.path.join(folder, "images.bin" if binary else "images.txt")
        with pytest.raises(DataError, match=rf"{re.escape(path)}.*image 2 has quaternion \[0.0, 0.0, 0.0, 0.0\]"):
            colmap.read(str(tmp_path / str(binary)))
    with pytest.raises(DataError, match=r"there: image 5 has quaternion \[nan"):
        colmap.poses({5: dict(qvec=np.array([np.nan, 0, 0, 1]), tvec=np.zeros(3), name="x")}, where="there")


def test_missing_image_and_missing_camera(tmp_path):
    folder = write_scene(str(tmp_path), False)
    os.remove(tmp_path / "images" / "b" / "c.png")
    with pytest.raises(
        DataError,
        match=rf"{re.escape(str(tmp_path))}/images/b/c.png not found: {re.escape(folder)}/images.txt names image 11",
    ):
        colmap.read(str(tmp_path))
    model = known_model()
    model[1][7]["camera_id"] = 99
    folder = write_scene(str(tmp_path / "cam"), True, model)
    with pytest.raises(
        DataError, match=rf"{re.escape(folder)}/images.bin: image 7 \(a.png\) has camera_id 99.*no such camera"
    ):
        colmap.read(str(tmp_path / "cam"))


@pytest.mark.parametrize("name", ["cameras", "images", "points3D"])
def test_truncated_bin(tmp_path, name):
    folder = write_scene(str(tmp_path), True)
    path = os.path.join(folder, name + ".bin")
    data = open(path, "rb").read()
    for cut in (len(data) - 1, len(data) // 2, 5, 0):
        with open(path, "wb") as f:
            f.write(data[:cut])
        with pytest.raises(DataError, match=rf"{re.escape(path)} is truncated"):
            colmap.read_model(folder)
    with open(path, "wb") as f:
        f.write(data + b"\0")
    with pytest.raises(DataError, match=rf"{re.escape(path)} has 1 bytes after its last record"):
        colmap.read_model(folder)


def test_txt_lines_with_the_wrong_field_count(tmp_path):
    folder = write_scene(str(tmp_path), False)
    for name, edit in [
        ("cameras", lambda f: f[:-1] if f[1] == "RADIAL" else f),  # a parameter short
        ("images", lambda f: f[:9] if len(f) == 10 and f[9] == "d.png" else f),  # no name
        ("images", lambda f: f[:-1] if f == ["1.5", "2.5", "-1"] else f),  # unseen.png's POINTS2D a field short
        ("points3D", lambda f: f + ["7"] if f[0] == "103" else f),  # half a track entry
    ]:
        path = os.path.join(folder, name + ".txt")
        lines = open(path).read().split("\n")
        new = [" ".join(edit(line.split())) if line and not line.startswith("#") else line for line in lines]
        changed = [n for n, (a, b) in enumerate(zip(lines, new), 1) if a != b]
        assert changed, name
        with open(path, "w") as f:
            f.write("\n".join(new))
        with pytest.raises(DataError, match=rf"{re.escape(path)}: line {changed[0]} has \d+ fields"):
            colmap.read_model(folder)
        with open(path, "w") as f:
            f.write("\n".join(lines))
        colmap.read_model(folder)  # restored
    path = os.path.join(folder, "points3D.txt")
    lines = open(path).read().split("\n")
    lines[5] = " ".join(lines[5].split()[:1] + ["x"] + lines[5].split()[2:])  # a non-number for X
    with open(path, "w") as f:
        f.write("\n".join(lines))
    with pytest.raises(
        DataError, match=rf"{re.escape(path)}: line 6: the point line holds a field that is not a number"
    ):
        colmap.read_model(folder)


def test_unsupported_model(tmp_path):
    folder = write_scene(str(tmp_path), False)
    path = os.path.join(folder, "cameras.txt")
    text = open(path).read().replace("PINHOLE 32 24 30.5 29.25 16.5 11.75", "FULL_OPENCV 32 24 30.5 29.25 16.5 11.75")
    with open(path, "w") as f:
        f.write(text)
    with pytest.raises(
        DataError, match=rf"{re.escape(path)}: camera 2 has camera model 'FULL_OPENCV', which is not supported"
    ):
        colmap.read_model(folder)
    folder = write_scene(str(tmp_path / "bin"), True)
    path = os.path.join(folder, "cameras.bin")
    data = bytearray(open(path, "rb").read())
    assert data[12] == 0  # the first camera's model id (SIMPLE_PINHOLE), after the count and its camera id
    data[12] = 6
    with open(path, "wb") as f:
        f.write(bytes(data))
    with pytest.raises(
        DataError, match=rf"{re.escape(path)}: camera 1 has camera model id 6 \(FULL_OPENCV\), which is not"
    ):
        colmap.read_model(folder)


def test_folding_camera_in_a_model(tmp_path):
    model = known_model()
    model[0][5]["params"] = np.array([15.0, 18.0, 17.5, -0.6, 0.0])
    for binary in (False, True):
        folder = write_scene(str(tmp_path / str(binary)), binary, model)
        path = os.path.join(folder, "cameras.bin" if binary else "cameras.txt")
        with pytest.raises(
            DataError, match=rf"{re.escape(path)}: camera 5 \(RADIAL, k1=-0.6 k2=0 k3=0\) folds the image"
        ):
            colmap.read(str(tmp_path / str(binary)))


# ----------------------------------------------------------------------------- the juicebox capture
def llff_to_colmap(llff_dir, out_dir, factor=4):
    """A COLMAP scene (text model) of an LLFF capture: out_dir/images/ links to (or copies of)
    llff_dir/images_<factor>/, and out_dir/sparse/0/ holds one PINHOLE camera at that size
    (f/factor, principal point at the centre, as LLFF assumes) and an image a row of
    poses_bounds.npy (rows in the sorted names' order; rotation columns down, right, back).
    LLFF keeps only each camera's near/far bounds of its points, so the points are made up:
    for each camera, two on its optical axis at depth near and two at depth far, seen by that
    camera alone. colmap.bounds' 0.1 and 99.9 percentiles of [near, near, far, far] interpolate
    between equal depths, so they give back near and far: the reader needs no bounds override.
    Returns the OpenGL camera-to-world poses [N, 4, 4] and the bounds [N, 2], in that order."""
    pb = np.load(os.path.join(llff_dir, "poses_bounds.npy"))
    llff, bds = pb[:, :15].reshape(-1, 3, 5), pb[:, 15:17]
    src = os.path.join(llff_dir, f"images_{factor}")
    names = sorted(n for n in os.listdir(src) if n.lower().endswith((".jpg", ".jpeg", ".png")))
    assert len(names) == len(pb), f"{src} holds {len(names)} images, poses_bounds.npy {len(pb)} rows"
    h, w, f = llff[0, :, 4]
    height, width = round(h / factor), round(w / factor)
    shape = imageio.imread(os.path.join(src, names[0])).shape[:2]
    assert shape == (height, width), f"{names[0]} is {shape}, not the originals' {h:g}x{w:g} / {factor}"
    os.makedirs(os.path.join(out_dir, "images"), exist_ok=True)
    for name in names:
        dst = os.path.join(out_dir, "images", name)
        if not os.path.lexists(dst):
            try:
                os.symlink(os.path.abspath(os.path.join(src, name)), dst)
            except OSError:
                shutil.copy(os.path.join(src, name), dst)
    cx, cy = width / 2, height / 2
    cameras = {1: dict(model="PINHOLE", width=width, height=height, params=np.array([f / factor, f / factor, cx, cy]))}
    c2w = np.tile(np.eye(4), (len(pb), 1, 1))
    c2w[:, :3, :3] = np.stack([llff[:, :, 1], -llff[:, :, 0], llff[:, :, 2]], -1)  # (down, right, back) to OpenGL
    c2w[:, :3, 3] = llff[:, :, 3]
    images, xyz, track = {}, [], []
    for i, name in enumerate(names):
        qvec, tvec = colmap.from_c2w(c2w[i])
        forward = -c2w[i, :3, 2]
        for j, depth in enumerate((bds[i, 0], bds[i, 0], bds[i, 1], bds[i, 1])):
            xyz.append(c2w[i, :3, 3] + depth * forward)
            track.append(np.array([[i + 1, j]]))
        images[i + 1] = dict(
            qvec=qvec,
            tvec=tvec,
            camera_id=1,
            name=name,
            xys=np.tile([cx, cy], (4, 1)),
            point3D_ids=np.arange(4 * i + 1, 4 * i + 5),
        )
    points = dict(
        ids=np.arange(1, len(xyz) + 1),
        xyz=np.array(xyz),
        track=track,
        rgb=np.full((len(xyz), 3), 128, np.uint8),
        error=np.zeros(len(xyz)),
    )
    colmap.write_model(os.path.join(out_dir, "sparse", "0"), cameras, images, points, binary=False)
    return c2w, bds


@needs_juicebox
def test_juicebox_llff_poses_through_colmap(tmp_path):
    c2w, bds = llff_to_colmap(JUICEBOX, str(tmp_path))
    s = colmap.read(str(tmp_path))
    names = sorted(os.listdir(os.path.join(JUICEBOX, "images_4")))
    assert [os.path.basename(f) for f in s["files"]] == names and names[:3] == [
        "IMG_4831_0.jpg",
        "IMG_4831_1.jpg",
        "IMG_4831_10.jpg",
    ]
    np.testing.assert_allclose(s["poses"], c2w, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s["bounds"], bds, rtol=1e-9)
    assert 1.0 < bds[:, 0].min() and bds[:, 1].max() < 200  # the README's 1.25 .. 121
    f = np.load(os.path.join(JUICEBOX, "poses_bounds.npy"))[0, 14] / 4
    assert np.array_equal(s["intrinsics"], np.tile([f, f, 240.0, 135.0], (len(names), 1)))
    assert s["sizes"].tolist() == [[270, 480]] * len(names) and not s["distortion"].any()


# ----------------------------------------------------------------------------- the built-in COLMAP scene
W, N_VIEWS, SEED = 24, 10, 3


@pytest.fixture(scope="module")
def builtin_scenes(tmp_path_factory):
    """{(binary, distortion): scene folder} of the built-in COLMAP scene, one camera a view."""
    root = tmp_path_factory.mktemp("colmap")
    return {
        (b, d): prepare.write_colmap_scene(str(root / f"{b}-{d}"), W, N_VIEWS, SEED, binary=b, distortion=d)
        for b in (False, True)
        for d in (False, True)
    }


def stated_normalisation(c2w, bounds):
    """data/llff.py's normalisation written out: positions and bounds times s = 1 / (0.75 * least
    near), then every pose taken into the frame of the average pose (at the mean position, z the
    normalised sum of the z axes, x = normalise(sum of y axes x z), y = z x x)."""
    s = 1.0 / (0.75 * bounds.min())
    poses = c2w.copy()
    poses[:, :3, 3] *= s
    z = poses[:, :3, 2].sum(0) / np.linalg.norm(poses[:, :3, 2].sum(0))
    x = np.cross(poses[:, :3, 1].sum(0), z)
    x /= np.linalg.norm(x)
    avg = np.eye(4)
    avg[:3, :3], avg[:3, 3] = np.stack([x, np.cross(z, x), z], 1), poses[:, :3, 3].mean(0)
    return np.linalg.inv(avg) @ poses, bounds * s


def makers_bounds(root, c2w):
    """Each view's near/far as COLMAP's LLFF export takes them (0.1 and 99.9 percentiles), from the
    points whose tracks name it and the depths along the maker's own viewing axes."""
    points = colmap.read_model(os.path.join(root, "sparse", "0"))[2]
    out = []
    for n, pose in enumerate(c2w):
        seen = [k for k, t in enumerate(points["track"]) if n + 1 in t[:, 0]]
        depth = (points["xyz"][seen] - pose[:3, 3]) @ -pose[:3, 2]
        assert len(seen) >= 20 and (depth > 0).all()
        out.append((np.percentile(depth, 0.1), np.percentile(depth, 99.9)))
    return np.array(out)


@pytest.mark.parametrize("distortion", [False, True])
def test_builtin_scene_cameras_are_the_makers_normalised_and_text_equals_binary(builtin_scenes, distortion):
    c2w = prepare.forward_cameras(N_VIEWS, SEED).numpy()
    K, D = prepare.lens_cameras(W, N_VIEWS, SEED, distortion)
    text, binary = (colmap.cameras(builtin_scenes[(b, distortion)]) for b in (False, True))
    bounds = makers_bounds(builtin_scenes[(True, distortion)], c2w)
    poses, bounds = stated_normalisation(c2w, bounds)
    np.testing.assert_allclose(binary["poses"], poses, rtol=0, atol=1e-6)
    np.testing.assert_allclose(binary["bounds"], bounds, rtol=0, atol=1e-6)
    assert binary["names"] == [f"view_{k:03d}.png" for k in range(N_VIEWS)]
    np.testing.assert_allclose(binary["intrinsics"], K, rtol=1e-15, atol=0)
    assert len(np.unique(K[:, 0])) == N_VIEWS and np.abs(K[:, 2:] - W / 2).max() > 0.5  # a camera a view
    assert np.array_equal(binary["dist"], D) and D.any() == distortion
    assert binary["sizes"].tolist() == [[W, W]] * N_VIEWS
    assert binary["ndc"] == pytest.approx(tuple(np.median(2 * K[:, :2] / W, axis=0)), rel=1e-12)
    for key in ("poses", "bounds", "intrinsics", "dist", "sizes", "ndc", "names"):  # the same rays
        assert np.array_equal(text[key], binary[key]), key
    box = colmap.cameras(builtin_scenes[(True, distortion)], spherical=True)["poses"]
    np.testing.assert_allclose(np.sqrt((box[:, :3, 3] ** 2).sum(-1).mean()), 1.0, rtol=1e-12)


@pytest.mark.parametrize("distortion", [False, True])
def test_builtin_scene_loads_a_split_at_its_width_and_at_half(builtin_scenes, distortion):
    root = builtin_scenes[(True, distortion)]
    cams = colmap.cameras(root)
    K, D = prepare.lens_cameras(W, N_VIEWS, SEED, distortion)
    idx = llff.splits(N_VIEWS)["train"]
    pngs = np.stack([imageio.imread(os.path.join(root, "images", cams["names"][i])) for i in idx])
    images, alphas, poses, (h, w, intrinsics, dist, ndc), depths = colmap.load(root, "train", W)
    assert (h, w) == (W, W) and images.dtype == torch.float32 and depths is None
    assert torch.equal(images, torch.from_numpy(pngs.astype(np.float32) / 255)) and torch.all(alphas == 1)
    assert torch.equal(poses, torch.from_numpy(cams["poses"][idx].astype(np.float32)))
    assert intrinsics.dtype == torch.float64 and np.array_equal(intrinsics.numpy(), K[idx])
    assert (dist is None) != distortion and (dist is None or np.array_equal(dist.numpy(), D[idx]))
    assert ndc == cams["ndc"]
    half_images, _, _, (h2, w2, half_k, _, ndc2), _ = colmap.load(root, "train", W // 2)
    assert (h2, w2) == (W // 2, W // 2) and ndc2 == ndc
    np.testing.assert_allclose(half_k.numpy(), K[idx] / 2, rtol=1e-15)
    block = images.reshape(len(idx), W // 2, 2, W // 2, 2, 3).mean((2, 4))
    torch.testing.assert_close(half_images, block, rtol=0, atol=1e-6)
    assert torch.equal(colmap.load(root, "train")[0], images)  # res 0: the narrowest view's width
    test = colmap.load(root, "test", W, skip=2)
    assert np.array_equal(test[3][2].numpy(), K[llff.splits(N_VIEWS)["test"][::2]])


def test_builtin_images_are_rendered_through_the_lens(tmp_path):
    width, n = 48, 2
    root = prepare.write_colmap_scene(str(tmp_path), width, n, SEED)
    c2w = prepare.forward_cameras(n, SEED)
    K, D = prepare.lens_cameras(width, n, SEED)
    for view in range(n):
        img = imageio.imread(os.path.join(root, "images", f"view_{view:03d}.png")).reshape(-1, 3) / 255
        fx, fy, cx, cy = K[view]
        j, i = np.meshgrid(np.arange(width) + 0.5, np.arange(width) + 0.5, indexing="ij")
        xd, yd = ((i - cx) / fx).ravel(), ((j - cy) / fy).ravel()
        colours = []
        for x, y in (undistort(xd, yd, D[view]), (xd, yd)):  # through the lens, and a pinhole's
            d = torch.from_numpy(np.stack([x, -y, -np.ones_like(x)], -1)) @ c2w[view, :3, :3].T
            _, rgb, hit = prepare.cast(c2w[view, :3, 3].expand_as(d), d, boxes=prepare.BOXES + prepare.BACKDROP)
            colours.append(rgb.numpy())
        moved = np.flatnonzero(np.abs(colours[0] - colours[1]).max(-1) > 4 / 255)
        assert len(moved) >= 5, len(moved)  # the lens changes what these pixels see
        for p in moved[:: max(1, len(moved) // 8)]:
            np.testing.assert_allclose(img[p], colours[0][p], rtol=0, atol=0.5 / 255 + 1e-9)
            assert np.abs(img[p] - colours[1][p]).max() > 3 / 255


def copy_scene(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def test_builtin_scene_of_several_image_sizes(builtin_scenes, tmp_path):
    """A view twice the others' size (its camera scaled alike) is area-averaged to the common
    width; another aspect ratio, a size other than the camera's or res beyond the narrowest view's
    width is a DataError naming the image."""
    src = builtin_scenes[(True, True)]
    root = copy_scene(src, tmp_path / "big")
    folder = os.path.join(root, "sparse", "0")
    cameras, images, points = colmap.read_model(folder)
    cameras[2] = dict(cameras[2], width=2 * W, height=2 * W, params=cameras[2]["params"] * [2, 2, 2, 2, 1, 1, 1, 1])
    colmap.write_model(folder, cameras, images, points, binary=True)
    fname = os.path.join(root, "images", "view_001.png")  # camera 2's, in the train split
    imageio.imwrite(fname, np.repeat(np.repeat(imageio.imread(fname), 2, 0), 2, 1))
    got, want = colmap.load(root, "train"), colmap.load(src, "train")
    assert torch.equal(got[0], want[0]) and torch.equal(got[3][2], want[3][2])
    with pytest.raises(DataError, match=rf"res=48 is larger than .*view_000.png's width {W}"):
        colmap.load(root, "train", 2 * W)
    imageio.imwrite(fname, imageio.imread(os.path.join(src, "images", "view_001.png")))
    with pytest.raises(DataError, match=rf"{re.escape(fname)} is {W}x{W} but its camera is {2 * W}x{2 * W}"):
        colmap.load(root, "train")
    cameras[2] = dict(cameras[2], height=2 * W - 4)
    colmap.write_model(folder, cameras, images, points, binary=True)
    imageio.imwrite(fname, np.zeros((2 * W - 4, 2 * W, 3), np.uint8))
    with pytest.raises(
        DataError,
        match=r"view_001.png is 48x44 but .*view_000.png is 24x24: .*not supported: one aspect ratio per capture",
    ):
        colmap.load(root, "test")  # the test split does not hold view 1: the capture's sizes are checked


def test_prepare_writes_the_colmap_scene_once_binary_and_distorted(tmp_path, capsys):
    root = prepare.prepare(16, str(tmp_path), kind="colmap")
    assert root == os.path.join(str(tmp_path), "builtin", "colmap-16")
    assert sorted(os.listdir(os.path.join(root, "sparse", "0"))) == ["cameras.bin", "images.bin", "points3D.bin"]
    assert os.listdir(os.path.join(str(tmp_path), "builtin")) == ["colmap-16"]  # no temporary folder left
    assert "writing the built-in COLMAP scene" in capsys.readouterr().out
    scene = colmap.read(root)
    assert len(scene["files"]) == 24 and 250 <= scene["n_points"] <= 350
    np.testing.assert_array_equal(scene["distortion"], np.tile(prepare.COLMAP_DISTORTION, (24, 1)))
    assert prepare.prepare(16, str(tmp_path), kind="colmap") == root and capsys.readouterr().out == ""


def test_several_models_the_one_of_the_most_images_is_read_and_the_log_says_so(tmp_path):
    cameras, images, points, _, _ = model = known_model()
    write_scene(str(tmp_path), True, model, sparse=("sparse", "2"))  # all 7 images, as text below
    few = dict(list(images.items())[:3])
    for n, binary in (("0", True), ("1", False)):  # parts of the scene the mapper could not join to the rest
        colmap.write_model(os.path.join(tmp_path, "sparse", n), cameras, few, points, binary)
    scene = colmap.read(str(tmp_path))
    assert scene["model"] == os.path.join(str(tmp_path), "sparse", "2") and len(scene["names"]) == 7
    says = scenes.settings(str(tmp_path))["says"]
    assert "(sparse/2 read, the model of the most images: 7; sparse/0 3, sparse/1 3)" in says, says
    shutil.rmtree(tmp_path / "sparse" / "2")  # a tie: the first
    assert colmap.read(str(tmp_path))["model"] == os.path.join(str(tmp_path), "sparse", "0")
    shutil.rmtree(tmp_path / "sparse" / "0")  # no sparse/0 (a model deleted): still a COLMAP capture
    assert scenes.kind(str(tmp_path)) == "colmap"
    assert colmap.read(str(tmp_path))["model"] == os.path.join(str(tmp_path), "sparse", "1")


def test_rgba_images_keep_their_alpha_composited_as_a_blender_scenes(builtin_scenes, tmp_path):
    """A capture with its background removed: the alpha of its images is the views' alphas, and
    their colour is composited on the background before it is averaged down."""
    root = copy_scene(builtin_scenes[(True, False)], tmp_path / "rgba")
    names, rng = colmap.cameras(root)["names"], np.random.default_rng(2)
    for name in names:
        fname = os.path.join(root, "images", name)
        imageio.imwrite(fname, np.dstack([imageio.imread(fname), rng.integers(0, 256, (W, W), dtype=np.uint8)]))
    idx = llff.splits(N_VIEWS)["train"]
    x = np.stack([imageio.imread(os.path.join(root, "images", names[i])) for i in idx]).astype(np.float32) / 255
    on_white = x[..., :3] * x[..., 3:] + 1 - x[..., 3:]
    v = scenes.load(root, "train", W, background=1.0, space="ndc")
    np.testing.assert_allclose(v.alphas.numpy(), x[..., 3], atol=1e-6)
    np.testing.assert_allclose(v.images.numpy(), on_white, atol=1e-6)
    half = scenes.load(root, "train", W // 2, background=1.0, space="ndc")
    block = on_white.reshape(len(idx), W // 2, 2, W // 2, 2, 3).mean((2, 4))
    np.testing.assert_allclose(half.images.numpy(), block, atol=1e-6)
