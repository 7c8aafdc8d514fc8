"""data/lens.py: the equidistant fisheye against its closed form, each fisheye model of COLMAP undone at every
pixel edge of its image and back to 1e-10, a Newton's method that converges or says where it does not, and a
strong lens on which undistortion once sent rays far from their pixels undone at every pixel."""

import math

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import distort
from data import DataError, colmap, lens


def undistort(xd, yd, k):
    """data/lens.py's undistort of float64 arrays: (x_u, y_u, found)."""
    xd, yd = (torch.from_numpy(np.asarray(v, np.float64)) for v in (xd, yd))
    return tuple(v.numpy() for v in lens.undistort(xd, yd, torch.tensor(k, dtype=torch.float64)))


def test_a_fisheye_undistorts_to_the_closed_form():
    """The equidistant lens puts the ray at the angle theta from the axis at the radius theta_d(theta): the
    point (theta_d cos phi, theta_d sin phi) undistorts to (tan theta cos phi, tan theta sin phi), out to 85
    degrees; with every term 0, theta_d = theta, so a pixel's angle from the axis is its radius in focal lengths."""
    rng = np.random.default_rng(0)
    theta, phi = np.linspace(0.0, math.radians(85), 2001), rng.uniform(-math.pi, math.pi, 2001)
    for k in [(0.0, 0.0, 0.0, 0.0), (-0.03, 0.004, -0.0005, 0.00002), (0.05, -0.01, 0.002, -0.0001)]:
        t2 = theta * theta
        theta_d = theta * (1 + k[0] * t2 + k[1] * t2**2 + k[2] * t2**3 + k[3] * t2**4)
        xu, yu, ok = undistort(theta_d * np.cos(phi), theta_d * np.sin(phi), k)
        assert ok.all(), k
        np.testing.assert_allclose(xu, np.tan(theta) * np.cos(phi), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(yu, np.tan(theta) * np.sin(phi), rtol=1e-12, atol=1e-15)
    assert lens.bends(np.zeros((3, 4))) and not lens.bends(np.zeros((3, 5)))  # a fisheye of no distortion still bends


def fisheye_camera(model, params, w=64, h=48):
    cam = dict(model=model, width=w, height=h, params=np.array(params))
    return cam, colmap.intrinsics(cam), colmap.distortion(cam)


FISHEYES = {  # COLMAP's fisheye models: params, and the lens (k1, k2, k3, k4); 64 x 48, 60 to 85 degrees at the corners
    "SIMPLE_RADIAL_FISHEYE": ([30.0, 32.5, 23.5, -0.03], (-0.03, 0, 0, 0)),
    "RADIAL_FISHEYE": ([29.0, 31.0, 24.5, 0.02, -0.004], (0.02, -0.004, 0, 0)),
    "OPENCV_FISHEYE": ([30.0, 28.5, 32.0, 24.0, -0.02, 0.003, -0.0004, 0.00003], (-0.02, 0.003, -0.0004, 0.00003)),
}


@pytest.mark.parametrize("model", FISHEYES)
def test_each_fisheye_round_trips_at_every_pixel_edge_to_the_corners(model):
    """Every pixel edge of the image, corners included: undistorted and distorted again by the lens written
    apart (conftest.distort), back within 1e-10; the undistorted points distorted and undone, back within
    1e-10; and the corners' angles from the axis those of the closed form, the root of theta_d(theta) = r_c."""
    params, want = FISHEYES[model]
    cam, (fx, fy, cx, cy), k = fisheye_camera(model, params)
    assert k == want
    colmap.check_distortion(cam, "where")
    u, v = np.meshgrid(np.arange(65.0), np.arange(49.0))
    xd, yd = (u - cx) / fx, (v - cy) / fy
    xu, yu, ok = undistort(xd, yd, k)
    assert ok.all()
    x2, y2 = distort(xu, yu, k)
    assert max(np.abs(x2 - xd).max(), np.abs(y2 - yd).max()) <= 1e-10
    xa, ya, ok = undistort(*distort(xu, yu, k), k)
    assert ok.all() and max(np.abs(xa - xu).max(), np.abs(ya - yu).max()) <= 1e-10
    for j, i in [(0, 0), (0, -1), (-1, 0), (-1, -1)]:
        r_c = math.hypot(xd[j, i], yd[j, i])
        roots = np.roots([k[3], 0, k[2], 0, k[1], 0, k[0], 0, 1.0, -r_c])  # theta (1 + k1 theta^2 + ...) = r_c
        theta = min(z.real for z in roots if abs(z.imag) < 1e-12 and z.real > 0)
        assert math.radians(60) < theta < math.radians(85)
        assert abs(math.atan(math.hypot(xu[j, i], yu[j, i])) - theta) <= 1e-12


def test_a_fisheye_that_sees_90_degrees_from_its_axis_is_refused_and_its_rays_there_not_found():
    """Rays are made 1 deep along the axis: one at 90 degrees or more has no point on the plane z = 1."""
    cam, _, k = fisheye_camera("OPENCV_FISHEYE", [20.0, 20.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0])  # corner: 2 rad
    with pytest.raises(DataError, match=r"where: camera \? \(OPENCV_FISHEYE, k1=0 .*sees 114.6 degrees from its axis"):
        colmap.check_distortion(cam, "where")
    r = np.linspace(0.0, 2.0, 201)
    _, _, ok = undistort(r, np.zeros_like(r), k)
    assert np.array_equal(ok, r < math.pi / 2)


def test_undistortion_says_where_it_does_not_converge():
    """r (1 - 0.5 r^2) grows up to r = sqrt(2/3), radius sqrt(2/3) 2/3 = 0.5443, and falls beyond: points
    within that radius are undone (to the near inverse, r < sqrt(2/3), within 1e-12), points beyond it have
    no undistorted position where the lens is one to one, and are said not to be found."""
    k, peak = (-0.5, 0.0, 0.0, 0.0, 0.0), math.sqrt(2 / 3) * 2 / 3
    r = np.linspace(0.0, 0.7, 701)
    xu, _, ok = undistort(r, np.zeros_like(r), k)
    assert ok[r < peak - 1e-3].all() and not ok[r > peak + 1e-3].any()
    assert np.abs(distort(xu[ok], 0.0, k)[0] - r[ok]).max() <= 1e-12 and xu[ok].max() < math.sqrt(2 / 3)


# a strong wide lens: f = 2239 on 4000 x 3000, k = (k1, k2, p1, p2, k3), its r (1 + k1 r^2 + k2 r^4 + k3 r^6)
# growing to every corner, but slowly near r = 0.76
STRONG = (2239.0, 4000, 3000, (-0.96, 0.516, -0.001, -0.037, -0.017))


def test_a_strong_lens_is_undone_at_every_pixel_where_undistortion_once_diverged():
    """The lens passes the check, and at 400 x 300 (its pixels' centres, the f scaled with them) every ray
    pixel_rays makes lands on its own pixel through the lens (within 1e-3 px: fp32 rays), as every point of
    the float64 undistortion does within 1e-10. Before, 488 of the 120,000 rays missed their pixel by more than
    a pixel, by up to 1.2e7 px: steps taken after 4 halvings whether they helped or not, and no convergence test."""
    f, w, h, k = STRONG
    colmap.check_lens((f, f, w / 2, h / 2), w, h, k, "where", "camera 1", "OPENCV")
    f, w, h = f / 10, w // 10, h // 10
    j, i = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    _, rays_d = ns.pixel_rays(i, j, (f, f), (w / 2, h / 2), torch.eye(4), torch.tensor(k))
    x, y = distort(rays_d[..., 0].double().numpy(), -rays_d[..., 1].double().numpy(), k)
    assert (
        np.abs(x * f + w / 2 - (i.numpy() + 0.5)).max() < 1e-3
        and np.abs(y * f + h / 2 - (j.numpy() + 0.5)).max() < 1e-3
    )
    xd, yd = (i.double().numpy() + 0.5 - w / 2) / f, (j.double().numpy() + 0.5 - h / 2) / f
    xu, yu, ok = undistort(xd, yd, k)
    x, y = distort(xu, yu, k)
    assert ok.all() and max(np.abs(x - xd).max(), np.abs(y - yd).max()) <= 1e-10
