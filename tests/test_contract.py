"""Unbounded scenes: the contraction against its closed forms, the sampling of contracted rays, what a
capture decides, the video paths from a scene's own cameras, and a short run on the built-in walk-around
scene."""

import os
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nerf_single as ns
from conftest import tiny_config
from data import DataError, llff, scenes
from data.builtin import prepare as builtin


def directions(n, seed=0):
    return F.normalize(torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64), dim=-1)


# ----------------------------------------------------------------------------- the contraction
@pytest.mark.parametrize("r", [1.0, 2.5])
def test_contract_keeps_the_ball_and_puts_all_space_in_the_shell(r):
    d = directions(2000)
    inside = d * r * torch.rand(2000, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.equal(ns.contract(inside, r), inside)  # the identity, bit for bit
    n = r * torch.logspace(0, 15, 2000, dtype=torch.float64)[:, None]  # r ... 1e15 r
    out = ns.contract(d * n, r)
    torch.testing.assert_close(out, (2 - r / n) * r * d, rtol=1e-12, atol=0)  # the closed form
    assert (out.norm(dim=-1) < 2 * r).all() and (out.abs() < 2 * r).all()  # in the ball of 2r, so in the cube
    far = ns.contract((d * 1e18).float(), r)  # in float32 too, as far as its squares go
    torch.testing.assert_close(far, 2 * r * d.float(), atol=1e-6, rtol=0)


def test_contract_is_continuous_and_smooth_at_the_radius_and_monotone_along_rays():
    r, d = 1.5, directions(50, seed=1)
    eps = 1e-7
    a, b = ns.contract(d * (r - eps), r), ns.contract(d * (r + eps), r)
    assert (a - b).norm(dim=-1).max() < 3 * eps  # continuous, with slope 1 on both sides (C1)
    # monotone in |x| along every ray from the origin; from any point, a ray ends at 2r times its direction
    t = torch.linspace(0, 1e4, 20001, dtype=torch.float64)
    radial = ns.contract(d[:, None] * t[:, None], r).norm(dim=-1)
    assert (radial.diff(dim=-1) > 0).all()
    o = directions(50, seed=2) * 3 * r
    torch.testing.assert_close(ns.contract(o + 1e12 * d, r), 2 * r * d, atol=1e-9, rtol=0)


def test_the_ray_clock_is_linear_inside_linear_in_disparity_beyond_and_inverts():
    t_r = torch.tensor([[0.7], [2.0]], dtype=torch.float64)
    t = torch.cat([torch.linspace(0.01, 0.7, 50), torch.logspace(0, 5, 200)]).double().expand(2, -1)
    s = ns.ray_clock(t, t_r)
    torch.testing.assert_close(ns.ray_clock(s, t_r, inverse=True), t, rtol=1e-9, atol=1e-12)
    assert (s.diff(dim=-1) > 0).all() and (s < 2 * t_r).all()
    beyond = t > t_r
    torch.testing.assert_close(s[beyond], (t_r * (2 - t_r / t))[beyond])  # linear in 1 / t there
    h = 1e-6  # C1 at t_r: the slope is 1 on both sides
    slopes = [(ns.ray_clock(t_r + k * h, t_r) - ns.ray_clock(t_r + (k - 1) * h, t_r)) / h for k in (0, 1)]
    torch.testing.assert_close(slopes[0], slopes[1], atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------- contracted rays
def rays_from_cameras(n, seed=0):
    """Rays from cameras at radius 1 (as a capture's in its box), towards points within 0.5 of the centre."""
    o, g = directions(n, seed), torch.Generator().manual_seed(seed)
    aim = 0.5 * directions(n, seed + 1) * torch.rand(n, 1, dtype=torch.float64, generator=g)
    return o.float(), F.normalize(aim - o).float()


def test_contracted_segments_spread_samples_evenly_inside_and_in_disparity_beyond():
    o, d = rays_from_cameras(300)
    near, far, radius = 0.05, 200.0, 1.0
    idx, seg, _ = ns.contracted_segments(o, d, d, near, far, radius, 257)
    assert len(idx) == 300  # without a grid every ray is sampled
    torch.testing.assert_close(seg.t_knots[:, 0], torch.full((300,), near))
    # (in float32, t = t_r^2 / (2 t_r - s) near s = 2 t_r is as precise as 2 t_r - s: 1e-3 at 200 radii)
    torch.testing.assert_close(seg.t_knots[:, -1], torch.full((300,), far), rtol=1e-3, atol=0)
    # the length clock is the world's: it ends at far - near, so deltas are world distances
    torch.testing.assert_close(seg.w_knots[:, -1], torch.full((300,), far - near), rtol=1e-3, atol=0)
    t = seg.t_knots.double()
    dist = (o[:, None].double() + d[:, None].double() * t[..., None]).norm(dim=-1)
    inside, outside = dist < radius * (1 - 1e-4), dist > radius * (1 + 1e-4)  # not the knots at the sphere
    step = t.diff(dim=-1)
    for k in range(300):  # even in t while inside, even in 1 / t beyond the exit
        m = inside[k, 1:] & inside[k, :-1]
        if m.sum() > 2:
            assert step[k][m].std() / step[k][m].mean() < 1e-3
        out = outside[k]
        if out.sum() > 3:
            assert (1 / t[k][out]).diff().std() / (1 / t[k][out]).diff().abs().mean() < 1e-2
    shell = outside[:, 1:].float().mean().item()
    assert 0.2 < shell < 0.6, shell  # about half of the knots beyond the ball, as mip-NeRF 360's


class Dome(torch.nn.Module):
    """A field of contracted points: opaque grey beyond the contracted radius of a world sphere of radius R."""

    def __init__(self, R, radius):
        super().__init__()
        self.edge = 2 * radius - radius**2 / R  # |contract(x)| at |x| = R

    def forward(self, x, d):
        sigma = torch.where(x.norm(dim=-1) > self.edge, 1e4, 0.0)
        return torch.cat([torch.zeros_like(x), sigma[..., None]], -1)


@pytest.mark.parametrize("with_grid", [False, True])
def test_a_contracted_ray_finds_a_far_wall_at_its_world_depth(with_grid):
    """Rays from inside the ball to a dome 40 radii away: acc 1, and the depth its distance on the ray's clock
    to within the coarse samples' spacing there (even in disparity: tens of radii in t), whether or not the
    grid over the contracted cube skips the empty cells."""
    o, d = rays_from_cameras(200, seed=3)
    o = o * 0.8
    R, radius = 40.0, 1.0
    dome = Dome(R, radius)
    b = (o * d).sum(-1)
    truth = -b + (b**2 - (o * o).sum(-1) + R**2).sqrt()
    grid = None
    if with_grid:
        grid = ns.OccupancyGrid(2 * radius, 64, "cpu", ball=True)
        n = grid.cells
        ijk = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
        centres = (ijk + 0.5) * (2 * grid.bound / n) - grid.bound
        sigma = torch.where(centres.norm(dim=-1) > dome.edge - 0.1, 100.0, 0.0)
        grid.update(torch.arange(n**3), sigma, 1.0, 0.01, 0.05)
        outside = (centres.abs() - grid.bound / n).clamp(min=0).norm(dim=-1) >= grid.bound  # wholly outside the ball
        assert outside.any() and not grid.occupied[outside].any() and 0 < grid.occupied.float().mean() < 0.5
    idx, seg, _ = ns.contracted_segments(o, d, d, 0.05, 1000.0, radius, 129, grid)
    assert len(idx) == 200
    clock = seg.s_knots[:, -1] / ns.contracted_segments(o, d, d, 0.05, 1000.0, radius, 129)[1].s_knots[:, -1]
    assert (clock < 0.25).all() if with_grid else torch.equal(clock, torch.ones(200))  # the grid skips the rest
    query = ns.query_all if grid is None else grid.query
    out = ns.render_rays(dome, dome, seg, 32, 64, perturb=False, white_bkgd=False, query=query)
    assert (out["acc"] > 0.999).all()
    disc = b**2 - (o * o).sum(-1) + radius**2
    t_r = (disc.sqrt() - b)[:, None]  # every ray starts inside: where it leaves the ball
    spacing = (ns.ray_clock(torch.full_like(t_r, 1000.0), t_r) - ns.ray_clock(torch.full_like(t_r, 0.05), t_r)) / 31
    error = (ns.ray_clock(out["depth"][:, None], t_r) - ns.ray_clock(truth[:, None], t_r)).abs() / spacing
    assert error.max() < 0.6, error.max()  # the paper's PDF on the coarse midpoints: half a spacing or less


# ----------------------------------------------------------------------------- what a capture decides
@pytest.fixture(scope="module")
def around(tmp_path_factory):
    """The built-in walk-around scene, 32 px wide."""
    return builtin.write_around_scene(str(tmp_path_factory.mktemp("around") / "scene"), 32)


def test_a_capture_that_walks_around_with_a_far_background_is_contracted(around, tmp_path):
    cfg, says = scenes.resolve(ns.Config(scene_dir=around))
    cams = llff.cameras(around, cfg.factor, spherical=True)
    reach = np.linalg.norm(cams["poses"][:, :3, 3], axis=-1).max() + 2 * 3**0.5
    assert cams["bounds"].max() > reach  # the dome lies beyond any box around the cameras
    assert (cfg.scene_space, cfg.bound, cfg.white_bkgd) == ("contract", 2.0, False)
    assert cfg.near == pytest.approx(0.9 * cams["bounds"].min()) and cfg.far == pytest.approx(cams["bounds"].max())
    assert "contracted beyond radius 1" in says and "views within 76 degrees" in says
    # the same cameras, with bounds that stay inside the box: nothing lies beyond it, so a box
    near_only = str(tmp_path / "near_only")
    shutil.copytree(around, near_only)
    arr = np.load(os.path.join(near_only, "poses_bounds.npy"))
    arr[:, 16] = np.minimum(arr[:, 16], 1.2 * arr[:, 15])
    np.save(os.path.join(near_only, "poses_bounds.npy"), arr)
    boxed, says = scenes.resolve(ns.Config(scene_dir=near_only))
    assert boxed.scene_space == "box" and "in the box +-2" in says
    # asked for, a forward-facing capture is contracted too; a Blender scene never is
    forward = builtin.write_forward_scene(str(tmp_path / "forward"), 16)
    assert scenes.resolve(ns.Config(scene_dir=forward, scene_space="contract"))[0].scene_space == "contract"
    blender = builtin.write_scene(str(tmp_path / "b"), 8, splits={"train": 1, "test": 1})
    with pytest.raises(DataError, match="scene_space contract is for captures"):
        scenes.resolve(ns.Config(scene_dir=blender, scene_space="contract"))


# ----------------------------------------------------------------------------- video paths
def upright_cameras(up, centre, height, radius, azimuths):
    """Cameras held upright (level right axes) on a circle about `up` through `centre`, looking at it."""
    up = up / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    eyes = [centre + height * up + radius * (np.cos(t) * a + np.sin(t) * b) for t in azimuths]
    return np.stack([llff._viewmatrix(e - centre, up, e) for e in eyes]), (up, a, b)


def check_orbit_frames(poses, up, centre, height, radius):
    for c2w in poses.double().numpy():
        eye, back = c2w[:3, 3], c2w[:3, 2]
        rel = eye - centre
        assert np.allclose(back, rel / np.linalg.norm(rel), atol=1e-5)  # it looks at the centre
        assert rel @ up == pytest.approx(height, abs=1e-5)  # at the cameras' height
        assert np.linalg.norm(rel - (rel @ up) * up) == pytest.approx(radius, abs=1e-5)  # and radius
        assert abs(c2w[:3, 0] @ up) < 1e-5 and c2w[:3, 1] @ up > 0  # upright, as they were


def test_the_orbit_circles_the_cameras_centre_at_their_height_and_radius_with_their_up():
    up, centre = np.array([0.2, -0.3, 1.0]), np.array([0.5, -0.2, 0.1])
    rng = np.random.default_rng(0)
    poses, (up, _, _) = upright_cameras(up, centre, 0.8, 3.0, np.sort(rng.uniform(0, 2 * np.pi, 30)))
    orbit = scenes.path_poses(poses, None, 16, path="auto")  # the cameras go around: an orbit
    check_orbit_frames(orbit, up, centre, 0.8, 3.0)
    eyes = orbit.double().numpy()[:, :3, 3] - centre
    cos = (eyes[1:] * eyes[:-1]).sum(-1) / (np.linalg.norm(eyes[1:], axis=-1) * np.linalg.norm(eyes[:-1], axis=-1))
    turn = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.allclose(turn, turn[0], atol=1e-3)  # evenly round the whole circle


def test_cameras_that_walk_a_quarter_turn_get_an_arc_across_what_they_saw():
    up, centre = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    spans = np.radians(np.linspace(10, 100, 12))
    poses, (up, a, b) = upright_cameras(up, centre, 1.2, 2.0, spans)
    arc = scenes.path_poses(poses, None, 24, path="auto")
    check_orbit_frames(arc, up, centre, 1.2, 2.0)
    eyes = arc.double().numpy()[:, :3, 3]
    azimuth = np.degrees(np.arctan2(eyes @ b, eyes @ a))
    assert azimuth.min() == pytest.approx(10, abs=0.1) and azimuth.max() == pytest.approx(100, abs=0.5)
    with pytest.raises(Exception, match="path must be"):
        scenes.path_poses(poses, None, 4, path="zigzag")


def test_the_walk_around_scenes_orbit_looks_at_its_centre(around):
    """In the capture's box the centre is the origin and its cameras circle at radius 1."""
    cams = llff.cameras(around, 0, spherical=True)["poses"]
    path = scenes.camera_path(around, 12, space="contract")
    circle = scenes.circle(cams)
    assert np.linalg.norm(circle["centre"]) < 0.05 and 0.9 < circle["radius"] < 1.05
    check_orbit_frames(path, circle["up"], circle["centre"], circle["height"], circle["radius"])


# ----------------------------------------------------------------------------- a short run
def test_a_short_contracted_run_on_the_walk_around_scene_learns_its_test_views(around, tmp_path):
    """300 iterations of 256 rays at 32 x 24 in fp32, contracted as the scene decides: 16 dB or more on its 6
    test views (16.9 to 17.1 over seeds 0, 1, 2) and 4 dB above an untrained network (11.5 dB). Not asked here:
    that a box around the shapes scores lower on the background pixels, which at this length it does not (both fit
    the dome's mean colour); after 600 s at 64 px it does, 22.97 dB against the contracted run's 27.70
    (docs/results.md, 13)."""
    cfg = tiny_config(around, tmp_path, res=32, W=32, D=4, skip=1, L_pos=8, L_dir=3, N_coarse=16, N_fine=32,
                      batch_rays=256, lr=3e-3, n_iters=300, warmup_iters=20, i_save=300, i_print=100,
                      testskip=0, holdout="test", i_video=0)  # fmt: skip
    r = ns.restore(os.path.join(ns.train(cfg), "latest.pt"))
    assert r.cfg.scene_space == "contract"
    views = scenes.load_views(r.cfg, "test")
    torch.manual_seed(0)
    untrained = ns.evaluate(ns.make_model(r.cfg), views, r.cfg, None)["psnr"]
    trained = ns.evaluate(r.model, views, r.cfg, r.dtype)["psnr"]
    assert len(views.poses) == 6 and trained > 16.0 and trained > untrained + 4, (trained, untrained)
