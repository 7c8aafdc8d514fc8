"""Rays: through pixel centres of a pinhole camera, moved by its camera-to-world matrix, and the
orbit's cameras."""

import json
import math
import os

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import LEGO, distort, needs_lego
from data.blender import pose_spherical
from data.lens import undistort


def test_centre_ray_is_camera_minus_z():
    c2w = torch.eye(4)
    rays_o, rays_d = ns.get_rays(5, 7, 3.0, c2w)  # odd sizes: a pixel sits on the axis
    torch.testing.assert_close(rays_d[2, 3], torch.tensor([0.0, 0.0, -1.0]))
    assert torch.equal(rays_o, torch.zeros(5, 7, 3))


def test_rays_rotate_and_translate_with_c2w():
    a = 0.7
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    c2w = torch.eye(4)
    c2w[:3, :3] = R
    c2w[:3, 3] = torch.tensor([1.0, -2.0, 3.0])
    rays_o, rays_d = ns.get_rays(4, 6, 2.5, c2w)
    _, cam_d = ns.get_rays(4, 6, 2.5, torch.eye(4))
    torch.testing.assert_close(rays_d, cam_d @ R.T)
    torch.testing.assert_close(rays_o, c2w[:3, 3].expand(4, 6, 3))
    # the centre ray of a camera looks along -z of its rotation: -R[:, 2]
    _, d = ns.get_rays(3, 3, 2.5, c2w)
    torch.testing.assert_close(d[1, 1], -R[:, 2])


def pinhole_projection(o, d, c2w, focal, center):
    """The point o + d taken back into the camera's frame with a hand-written pinhole: its
    depth along the viewing axis and the pixel coordinates it projects to (x right, y up)."""
    R, t = c2w[:3, :3].double(), c2w[:3, 3].double()
    x, y, z = (R.T @ (o.double() + d.double() - t)).tolist()
    return -z, (center[0] + focal[0] * x / -z, center[1] - focal[1] * y / -z)


def test_every_ray_goes_through_its_pixel_centre():
    """Each ray of a camera (get_rays: every pixel of an off-centre, non-square-pixel camera), and
    each ray of a batch with its own camera (pixel_rays), starts at its camera and passes, at unit
    depth along the viewing axis, through its pixel's centre (i + 0.5, j + 0.5)."""
    H, W, focal, center = 3, 5, (4.0, 6.0), (2.2, 1.3)
    c2w = pose_spherical(30.0, -40.0, 3.0)
    rays_o, rays_d = ns.get_rays(H, W, focal, c2w, center)
    for j in range(H):
        for i in range(W):
            assert torch.equal(rays_o[j, i], c2w[:3, 3])
            depth, pixel = pinhole_projection(rays_o[j, i], rays_d[j, i], c2w, focal, center)
            assert depth == pytest.approx(1.0, abs=1e-6) and pixel == pytest.approx((i + 0.5, j + 0.5), abs=1e-5)
    cams = ((0.0, -30.0, 4.0), (90.0, -60.0, 2.5), (200.0, 10.0, 3.0))
    c2w = torch.stack([pose_spherical(*cam) for cam in cams])
    i, j = torch.tensor([1.0, 4.0, 0.0]), torch.tensor([2.0, 0.0, 7.0])
    o, d = ns.pixel_rays(i, j, focal, center, c2w)
    for k in range(3):
        assert torch.equal(o[k], c2w[k, :3, 3])
        depth, pixel = pinhole_projection(o[k], d[k], c2w[k], focal, center)
        assert depth == pytest.approx(1.0, abs=1e-6) and pixel == pytest.approx(
            (i[k].item() + 0.5, j[k].item() + 0.5), abs=1e-5
        )


@pytest.mark.parametrize("theta, phi, radius", [(0.0, -30.0, 4.0), (-150.0, -80.0, 1.5), (75.0, 10.0, 4.031)])
def test_pose_spherical_looks_at_the_origin_from_its_radius(theta, phi, radius):
    c2w = pose_spherical(theta, phi, radius).double()
    R, t = c2w[:3, :3], c2w[:3, 3]
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-6, rtol=0)
    assert torch.det(R).item() == pytest.approx(1.0, abs=1e-6)
    assert t.norm().item() == pytest.approx(radius, rel=1e-6)
    torch.testing.assert_close(-R[:, 2], -t / t.norm(), atol=1e-6, rtol=0)  # looks at the origin
    assert R[2, 0].item() == pytest.approx(0.0, abs=1e-6)  # no roll: x stays level
    assert R[2, 1].item() > 0  # and y points up
    assert math.degrees(math.asin(t[2] / radius)) == pytest.approx(-phi, abs=1e-4)  # elevation = -phi
    assert math.degrees(math.atan2(t[1], t[0])) % 360 == pytest.approx((90 - theta) % 360, abs=1e-4)


@needs_lego
def test_pose_spherical_reproduces_the_lego_test_cameras():
    with open(os.path.join(LEGO, "transforms_test.json")) as f:
        poses = torch.tensor([fr["transform_matrix"] for fr in json.load(f)["frames"]], dtype=torch.float64)
    for P in poses:
        t = P[:3, 3]
        r = t.norm().item()
        assert r == pytest.approx(4.0311, abs=1e-3)
        azimuth, elevation = math.degrees(math.atan2(t[1], t[0])), math.degrees(math.asin(t[2] / r))
        torch.testing.assert_close(pose_spherical(90 - azimuth, -elevation, r).double(), P, atol=1e-5, rtol=0)


def ndc_of_points(p, focal, width, height, near=1.0):
    """The projection of Appendix C written out: world points [N, 3] (z < 0) to NDC."""
    ax, ay = 2 * focal[0] / width, 2 * focal[1] / height
    return torch.stack([-ax * p[:, 0] / p[:, 2], -ay * p[:, 1] / p[:, 2], 1 + 2 * near / p[:, 2]], -1)


def world_of_ndc(q, focal, width, height, near=1.0):
    ax, ay = 2 * focal[0] / width, 2 * focal[1] / height
    z = 2 * near / (q[:, 2] - 1)
    return torch.stack([-q[:, 0] * z / ax, -q[:, 1] * z / ay, z], -1)


def test_ndc_rays_are_the_projection_of_their_world_rays():
    """Closed forms of NDC (Appendix C): the NDC ray through a world ray's points is their projection,
    a straight line; t' runs 0 at the near plane (z' = -1) to 1 at infinity (z' = 1), in depth
    order, t' = 1 - near / depth; and points of the NDC ray, mapped back, lie on the world ray."""
    focal, width, height = (30.0, 36.0), 40, 30
    g = torch.Generator().manual_seed(0)
    rays_o = torch.cat([torch.rand(5, 2, generator=g, dtype=torch.float64) - 0.5, torch.zeros(5, 1)], -1)
    rays_d = torch.cat([0.6 * torch.rand(5, 2, generator=g, dtype=torch.float64) - 0.3, -torch.ones(5, 1)], -1)
    o, d = ns.ndc_rays(rays_o, rays_d, (2 * focal[0] / width, 2 * focal[1] / height))
    for k in range(5):
        depths = torch.tensor([1.0, 1.5, 3.0, 10.0, 1e3], dtype=torch.float64)  # along -z: the ray's own t
        world = rays_o[k] + depths[:, None] * rays_d[k]
        q = ndc_of_points(world, focal, width, height)
        t = 1 - 1.0 / depths  # the near plane at depth 1
        torch.testing.assert_close(o[k] + t[:, None] * d[k], q)  # the projected points lie on the NDC ray
        assert q[0, 2].item() == pytest.approx(-1.0) and (o[k] + d[k])[2].item() == pytest.approx(1.0)
        assert (torch.diff(t) > 0).all() and (torch.diff(q[:, 2]) > 0).all()  # depth order kept
        back = world_of_ndc(
            o[k] + torch.linspace(0, 0.99, 7, dtype=torch.float64)[:, None] * d[k], focal, width, height
        )
        off_ray = torch.linalg.cross(back - rays_o[k], rays_d[k].expand_as(back)).norm(dim=-1) / rays_d[k].norm()
        assert off_ray.max() < 1e-9


LENSES = {  # COLMAP's models with distortion, as (k1, k2, p1, p2, k3), and its fisheyes, as (k1, k2, k3, k4)
    "SIMPLE_RADIAL": (-0.15, 0.0, 0.0, 0.0, 0.0),
    "RADIAL": (-0.15, 0.02, 0.0, 0.0, 0.0),
    "OPENCV": (-0.15, 0.02, 0.002, -0.003, 0.0),
    "FULL_OPENCV, k3": (-0.15, 0.02, 0.002, -0.003, 0.005),
    "SIMPLE_RADIAL_FISHEYE": (-0.03, 0.0, 0.0, 0.0),
    "OPENCV_FISHEYE": (-0.02, 0.003, -0.0004, 0.00003),
}


@pytest.mark.parametrize("model", LENSES)
def test_undistortion_inverts_the_lens_to_a_ten_thousandth_of_a_pixel(model):
    """Every pixel of a 64 x 60 image, corners included: the undistorted point, distorted again by
    the lens's forward model (conftest.distort, numpy, written apart), lands within 1e-4 px of the pixel."""
    k, (fx, fy, cx, cy) = LENSES[model], (52.0, 50.0, 33.0, 29.0)
    v, u = np.meshgrid(np.linspace(0, 60, 61), np.linspace(0, 64, 65), indexing="ij")
    xd, yd = (u - cx) / fx, (v - cy) / fy
    xu, yu, ok = undistort(torch.from_numpy(xd), torch.from_numpy(yd), torch.tensor(k))
    x, y = distort(xu.numpy(), yu.numpy(), k)
    assert ok.all() and max(np.abs(x - xd).max() * fx, np.abs(y - yd).max() * fy) < 1e-4
    assert np.abs(xu.numpy() - xd).max() * fx > 1.0  # the lens moves the corners by pixels


def test_a_camera_without_distortion_makes_the_same_rays_bit_for_bit():
    c2w = pose_spherical(30.0, -40.0, 3.0)
    i, j = torch.rand(100) * 64, torch.rand(100) * 60
    plain = ns.pixel_rays(i, j, (52.0, 50.0), (33.0, 29.0), c2w)
    zero = ns.pixel_rays(i, j, (52.0, 50.0), (33.0, 29.0), c2w, torch.zeros(100, 5))
    assert all(torch.equal(a, b) for a, b in zip(plain, zero))
