"""The occupancy sampler: the ray-box clip, the grid (cells, measurements, the schedule), render_rays
with a grid and early ray termination against analytic fields, and the packed batches."""

import math

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import nerf_single as ns
from conftest import occ_config, scene_config
from data.blender import pose_spherical

INF = math.inf


def render(coarse, fine, rays_o, rays_d, N_coarse, N_fine, grid, training=False, **settings):
    """render_batch with these networks and settings: the occupancy sampler where grid is given."""
    cfg = scene_config(N_coarse=N_coarse, N_fine=N_fine, sampler="occupancy" if grid else "uniform", **settings)
    viewdirs = ns.unit(rays_d)
    return ns.render_batch({"coarse": coarse, "fine": fine}, rays_o, rays_d, viewdirs, ns.sampling(cfg), grid, training)


@pytest.mark.parametrize(
    "o, d, t_in, t_out",
    [
        ((-3, 0, 0), (1, 0, 0), 2, 4),  # along x; y and z are zero inside their slabs
        ((-3, 0, 0), (2, 0, 0), 1, 2),  # t is in units of d, not of distance
        ((3, 0.5, -0.5), (-1, 0, 0), 2, 4),  # negative direction
        ((-2, -3, 0.5), (1, 1, 0), 2, 3),  # oblique: enters through y, leaves through x
        ((0, 0, -3), (0.1, 0.2, 1), 2, 4),  # all components non-zero
        ((0.5, 3, 0), (0, -1, 0.4), 2, 2.5),  # leaves through z
        ((0, 0, 0), (1, 0, 0), -1, 1),  # starts inside: t_in < 0
        ((0.2, -0.3, 0.9), (0, 0, 0), -INF, INF),  # no direction at all, inside: every t
        ((-3, 1, 0), (1, 0, 0), 2, 4),  # on the boundary of the y slab counts as inside
    ],
)
def test_ray_box_entry_and_exit(o, d, t_in, t_out):
    for dtype in (torch.float32, torch.float64):
        a, b = ns.ray_box(torch.tensor([o], dtype=dtype), torch.tensor([d], dtype=dtype), 1.0)
        assert a.item() == pytest.approx(t_in, rel=1e-6) and b.item() == pytest.approx(t_out, rel=1e-6), (a, b)


@pytest.mark.parametrize(
    "o, d",
    [
        ((-3, 2, 0), (1, 0, 0)),  # parallel to y's slab, outside it
        ((-3, 0, 1.01), (1, 0, 0)),
        ((-2, -2, -2), (1, 2, 4)),  # oblique: the slabs' intervals [1,3], [.5,1.5], [.25,.75] do not meet
        ((0, 0, -3), (1, 0, 0.2)),  # passes beside the box
        ((3, 3, 3), (0, 0, 0)),  # no direction, outside
    ],
)
def test_ray_box_misses(o, d):
    t_in, t_out = ns.ray_box(torch.tensor([o], dtype=torch.float32), torch.tensor([d], dtype=torch.float32), 1.0)
    assert not torch.isnan(t_in).any() and not torch.isnan(t_out).any()
    assert (t_in >= t_out).all(), (t_in, t_out)


def test_ray_box_zero_component_outside_its_slab_is_an_infinite_miss():
    t_in, t_out = ns.ray_box(torch.tensor([[-3.0, 2.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0]]), 1.0)
    assert t_in.item() == INF and t_out.item() == -INF


def test_ray_box_batch_with_negative_zero():
    o = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    d = torch.tensor([[1.0, -0.0, -0.0], [-0.0, 0.0, -2.0]])
    t_in, t_out = ns.ray_box(o, d, 1.5)
    torch.testing.assert_close(t_in, torch.tensor([1.5, 1.25]))
    torch.testing.assert_close(t_out, torch.tensor([4.5, 2.75]))


def ball_sigma(x, r=0.5, sigma=100.0):
    return torch.where(x.norm(dim=-1) < r, torch.full_like(x[..., 0], sigma), torch.zeros_like(x[..., 0]))


def logit(c):
    return math.log(c / (1.0 - c))


class Field(nn.Module):
    """An analytic stand-in for NeRF: sigma(x) from `sigma_fn`, a constant colour, and a
    record of the points it was evaluated on. `count` is the number of distinct points:
    batches padded with repeats of a point (render_rays' packed) add nothing to it."""

    def __init__(self, sigma_fn, colour=(0.2, 0.5, 0.8)):
        super().__init__()
        self.sigma_fn, self.logits = sigma_fn, torch.tensor([logit(c) for c in colour])
        self.points = []

    def density(self, x):
        return self.sigma_fn(x)

    def forward(self, x, d):
        assert x.shape[:-1] == torch.broadcast_shapes(x.shape[:-1], d.shape[:-1])
        self.points.append(x.detach().reshape(-1, 3).clone())
        return torch.cat([self.logits.expand(*x.shape[:-1], 3), self.sigma_fn(x)[..., None]], -1)

    def seen(self):
        return torch.unique(torch.cat(self.points), dim=0) if self.points else torch.zeros(0, 3)

    @property
    def count(self):
        return len(self.seen())


def camera_rays(H=16, W=16, theta=30.0, phi=-30.0, focal=24.0):
    o, d = ns.get_rays(H, W, focal, pose_spherical(theta, phi, 4.0))
    return o.reshape(-1, 3), d.reshape(-1, 3)


def measure_and_update(grid, sigma_fn, ids, decay, thresh):
    grid.seen.fill_(1.0)  # every cell in sight of a training ray: these tests are of the density alone
    grid.update(ids, grid.measure(sigma_fn, ids), decay, thresh, sight=0.05)


def ball_grid(sigma_fn, res=16, bound=1.5, updates=1):
    torch.manual_seed(0)
    g = ns.OccupancyGrid(bound, res, "cpu")
    for _ in range(updates):
        measure_and_update(g, sigma_fn, torch.arange(res**3), decay=0.95, thresh=0.01)
    return g


def test_cell_indices_of_known_points():
    g = ns.OccupancyGrid(1.0, 4, "cpu")  # cells of 0.5: index ((i * 4) + j) * 4 + k
    pts = torch.tensor(
        [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [-0.9, 0.1, 0.6], [0.99, -0.99, 0.49], [-1.0, 1.0, -1.0]]
    )
    assert g.cell(pts).tolist() == [0, 63, 42, 11, 50, 12]


def test_cell_indices_at_the_largest_grid_match_the_formula_on_all_three_axes_at_once():
    """cell works an axis at a time in int32: the same indices as the formula on [..., 3] in int64, for points
    inside and outside the box, in march's layout (an axis a block), up to 512^3 - 1 (occ_res's largest)."""
    g = ns.OccupancyGrid.__new__(ns.OccupancyGrid)  # cell reads bound and cells only: no 512^3 arrays
    g.bound, g.cells = 1.5, 512
    pts = (torch.rand(3, 60, 50, generator=torch.Generator().manual_seed(0)) * 4 - 2).movedim(0, -1)
    pts[0, :3] = torch.tensor([[1.5, 1.5, 1.5], [9.0, 9.0, 9.0], [-9.0, -1.5, 1.4999]])
    ijk = ((pts + 1.5) * (512 / 3.0)).long().clamp(0, 511)
    assert torch.equal(g.cell(pts), (ijk[..., 0] * 512 + ijk[..., 1]) * 512 + ijk[..., 2])
    assert g.cell(pts)[0, :3].tolist() == [512**3 - 1, 512**3 - 1, 511]


def test_lookup_is_false_outside_the_box_and_reads_the_cell():
    g = ns.OccupancyGrid(1.0, 4, "cpu")
    pts = torch.tensor([[0.99, 0, 0], [1.01, 0, 0], [0, -1.2, 0], [0, 0, 5], [0.1, 0.1, 0.1], [-0.1, 0.1, 0.1]])
    assert g.lookup(pts).tolist() == [True, False, False, False, True, True]
    g.occupied[42] = False  # the cell of (0.1, 0.1, 0.1)
    assert g.lookup(pts).tolist() == [True, False, False, False, False, True]


def cell_corner_distances(res, bound):
    """Per cell (flat index order), the least and greatest distance of its points to the origin."""
    edges = np.linspace(-bound, bound, res + 1)
    lo, hi = edges[:-1], edges[1:]
    near = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(abs(lo), abs(hi)))
    far = np.maximum(abs(lo), abs(hi))
    n = np.sqrt(near[:, None, None] ** 2 + near[None, :, None] ** 2 + near[None, None, :] ** 2).ravel()
    f = np.sqrt(far[:, None, None] ** 2 + far[None, :, None] ** 2 + far[None, None, :] ** 2).ravel()
    return torch.from_numpy(n), torch.from_numpy(f)


def test_update_marks_the_cells_a_ball_covers():
    torch.manual_seed(0)
    res, bound = 16, 1.0
    g = ns.OccupancyGrid(bound, res, "cpu")
    measure_and_update(g, ball_sigma, torch.arange(res**3), decay=0.95, thresh=0.01)
    near, far = cell_corner_distances(res, bound)
    inside, outside = far < 0.5, near > 0.5
    assert inside.sum() >= 32 and outside.sum() > 3000
    assert g.occupied[inside].all()
    assert not g.occupied[outside].any()
    assert (g.density[outside] == 0).all() and (g.density[inside] == 100).all()
    # the boundary cells hold what their one random point saw
    boundary = ~inside & ~outside
    assert (g.occupied[boundary] == (g.density[boundary] > 0)).all()
    assert 0 < g.occupied[boundary].sum() < boundary.sum()


def test_update_keeps_a_decayed_running_maximum_and_every_cell_forgets():
    """Every cell decays at every update, measured or not: a cell the scene no longer holds fades
    (a grid that decayed only what it re-measured kept its fog for thousands of iterations)."""
    g = ns.OccupancyGrid(1.0, 2, "cpu")
    cells = torch.tensor([0, 3, 5])
    rest = torch.tensor([1, 2, 4, 6, 7])
    measure_and_update(g, lambda x: torch.full_like(x[..., 0], 10.0), cells, decay=0.9, thresh=0.01)
    assert g.density[cells].tolist() == pytest.approx([10.0] * 3) and (g.density[rest] == 0).all()
    measure_and_update(g, lambda x: torch.zeros_like(x[..., 0]), cells, decay=0.9, thresh=0.01)
    assert g.density[cells].tolist() == pytest.approx([9.0] * 3)
    measure_and_update(g, lambda x: torch.full_like(x[..., 0], 8.0), cells, decay=0.9, thresh=0.01)
    assert g.density[cells].tolist() == pytest.approx([8.1] * 3)  # 0.9 * 9 beats 8
    measure_and_update(g, lambda x: torch.full_like(x[..., 0], -5.0), cells[:1], decay=0.5, thresh=0.01)
    assert g.density[cells].tolist() == pytest.approx([4.05, 4.05, 4.05])  # negative density is zero
    measure_and_update(g, lambda x: torch.full_like(x[..., 0], 20.0), cells[1:], decay=0.5, thresh=0.01)
    assert g.density[cells].tolist() == pytest.approx([2.025, 20.0, 20.0])  # cell 0 not measured: it decays
    assert (g.density[rest] == 0).all()
    for _ in range(80):  # cell 0 gone once alpha across it, 1 - exp(-sigma), falls below the threshold
        measure_and_update(g, lambda x: torch.full_like(x[..., 0], 20.0), cells[1:], decay=0.9, thresh=0.01)
    assert g.density[0].item() == pytest.approx(2.025 * 0.9**80, rel=1e-5)
    assert g.occupied.tolist() == [False, False, False, True, False, True, False, False]


def test_low_density_keeps_the_densest_cells_occupied():
    """While all density is far below the threshold, the cells above the mean stay."""
    torch.manual_seed(0)
    res = 16
    g = ns.OccupancyGrid(1.0, res, "cpu")
    measure_and_update(g, lambda x: 1e-4 + 1e-3 * (x.norm(dim=-1) < 0.5), torch.arange(res**3), decay=0.95, thresh=0.01)
    alpha_max = -math.expm1(-1.1e-3 * 2 / res)
    assert alpha_max < 0.01  # every cell is below the threshold ...
    near, far = cell_corner_distances(res, 1.0)
    assert g.occupied[far < 0.5].all() and not g.occupied[near > 0.5].any()  # ... yet the ball stays


def test_a_grid_that_measured_no_density_stays_fully_occupied():
    """A network with zero density everywhere must not empty the grid: with every ray
    skipped, nothing could ever be learnt again."""
    g = ns.OccupancyGrid(1.0, 8, "cpu")
    measure_and_update(g, lambda x: torch.zeros_like(x[..., 0]), torch.arange(8**3), decay=0.95, thresh=0.01)
    assert g.occupied.all()
    measure_and_update(g, lambda x: 50.0 * (x.norm(dim=-1) < 0.5), torch.arange(8**3), decay=0.95, thresh=0.01)
    assert 0 < g.occupied.sum() < 8**3  # once density is seen, empty cells go


def test_grid_state_dict_round_trip_and_mismatch(tmp_path):
    torch.manual_seed(0)
    a = ns.OccupancyGrid(1.5, 8, "cpu")
    measure_and_update(a, lambda x: ball_sigma(x, 0.8), torch.arange(8**3), decay=0.95, thresh=0.01)
    a.seen.uniform_()  # what training rays saw: random here
    torch.save(a.state_dict(), tmp_path / "g.pt")
    b = ns.OccupancyGrid(1.5, 8, "cpu")
    b.seen.zero_()
    b.load_state_dict(torch.load(tmp_path / "g.pt", weights_only=True))
    assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in ns.OccupancyGrid.STATE)
    older = {k: v for k, v in a.state_dict().items() if k != "seen"}  # saved before grids kept the record
    b.load_state_dict(older)
    assert torch.equal(b.seen, torch.ones(8**3)) and torch.equal(a.occupied, b.occupied)
    assert not b.occupied.all() and b.occupied.any()
    pts = torch.rand(1000, 3) * 4 - 2
    assert torch.equal(a.lookup(pts), b.lookup(pts))
    for bound, res in [(1.5, 16), (1.0, 8)]:
        with pytest.raises(ValueError, match=r"8\^3 cells in \+-1.5"):
            ns.OccupancyGrid(bound, res, "cpu").load_state_dict(a.state_dict())


BLOCK = 2  # occ_block of the sweeps' tests: the cpu preset's


def centres(grid):
    """The centre of each cell of grid [cells^3, 3], in flat index order."""
    ijk = torch.stack(torch.meshgrid(*[torch.arange(grid.cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return (ijk + 0.5) * (2 * grid.bound / grid.cells) - grid.bound


def blocks(grid):
    """The block of BLOCK^3 cells each cell of grid lies in (flat indices of the grid of blocks), and that grid."""
    lattice = ns.OccupancyGrid(grid.bound, grid.cells // BLOCK, "cpu")
    return lattice.cell(centres(grid)), lattice


def swept(grid, pts):
    """Each cell's point if pts are a sweep of grid (one point in each block of BLOCK^3 cells), else None."""
    block, lattice = blocks(grid)
    own = lattice.cell(pts)
    if sorted(own.tolist()) != list(range(lattice.cells**3)):
        return None
    return pts[own.argsort()][block]


def test_update_grid_sweeps_by_blocks_then_every_cell_then_measures_random_and_occupied_cells():
    """The warm-up's sweeps but the last measure one random point in each block of BLOCK^3 cells and give its
    sigma to the block's cells, the last a point in every cell; after them, 1/64 of the cells at random and as many
    occupied ones, a point in each."""
    cfg = scene_config(occ_res=16, occ_warmup=4, occ_block=BLOCK)
    n = cfg.occ_res**3
    measured = []

    def ball(x):
        measured.append(x.clone())
        return ball_sigma(x)

    grid = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu")
    torch.manual_seed(0)
    ns.update_grid(grid, ball, cfg.occ_warmup, cfg)
    pts = torch.cat(measured)
    assert len(pts) == n // BLOCK**3
    own = swept(grid, pts)  # each cell's point: its block's
    assert own is not None and torch.equal(grid.density, ball_sigma(own))
    assert not torch.equal(grid.density, ball_sigma(pts[:1]).expand(n))  # the ball: both values
    occupied = grid.occupied.clone()
    assert 0 < occupied.sum() < n // 8  # few occupied cells: a random pick is rarely one
    sweeps = []
    for it in range(cfg.occ_warmup + cfg.occ_every, cfg.occ_warmup + 70 * cfg.occ_every + 1, cfg.occ_every):
        measured.clear()
        occupied = grid.occupied.clone()
        grid.seen.fill_(1.0)  # every cell in sight
        ns.update_grid(grid, ball, it, cfg)
        cells = grid.cell(torch.cat(measured))
        if len(cells) == n // BLOCK**3:
            sweeps.append(((it - cfg.occ_warmup) // cfg.occ_every, "blocks"))
            assert swept(grid, torch.cat(measured)) is not None
        elif len(cells) == n:
            sweeps.append(((it - cfg.occ_warmup) // cfg.occ_every, "cells"))
            assert sorted(cells.tolist()) == list(range(n))
        else:  # 1/64 of the cells at random, and as many occupied ones
            assert len(cells) == 2 * (n // 64)
            assert occupied[cells[n // 64 :]].all() and not occupied[cells[: n // 64]].all()
    kinds = ["blocks"] * (ns.SWEEPS - 2) + ["cells"]  # the warm-up's sweeps after the first, then no more
    assert sweeps == [(ns.SWEEP_EVERY * k, kind) for k, kind in zip(range(1, ns.SWEEPS), kinds)]


def test_a_wall_one_cell_thin_that_the_sweeps_by_blocks_miss_in_part_the_last_sweep_finds_whole():
    """A wall of density, the cells of one layer (the second of its blocks): a block's random point lies in it
    half the time, so the first sweep finds about half of the wall, the sweeps by blocks more, and the last sweep
    (a point in every cell) all of it, each wall cell occupied from then on."""
    cfg = scene_config(occ_res=16, occ_warmup=4, occ_block=BLOCK)
    grid, size = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu"), 2 * cfg.bound / cfg.occ_res
    lo = -cfg.bound + 9 * size

    def wall_sigma(x):
        return torch.where((x[..., 0] >= lo) & (x[..., 0] < lo + size), 100.0, 0.0)

    wall = torch.arange(16**3) // 16**2 == 9
    torch.manual_seed(0)
    found = {}
    for k in range(0, (ns.SWEEPS - 1) * ns.SWEEP_EVERY + 64):
        grid.seen.fill_(1.0)  # every cell in sight
        ns.update_grid(grid, wall_sigma, cfg.occ_warmup + k * cfg.occ_every, cfg)
        found[k] = grid.occupied[wall].float().mean().item()
        if k >= (ns.SWEEPS - 1) * ns.SWEEP_EVERY:
            assert grid.occupied[wall].all(), k
    last_by_blocks = (ns.SWEEPS - 2) * ns.SWEEP_EVERY
    assert 0.3 < found[0] < 0.7 and found[0] < found[last_by_blocks] < 1.0, found


def test_without_a_warm_up_the_first_update_still_sweeps_every_block():
    """occ_warmup 0: the first update (at occ_every) is the full sweep, not a sample of 1/64
    that would leave every other cell empty: blocks inside the ball are occupied, those outside not."""
    cfg = scene_config(occ_res=8, occ_warmup=0, occ_every=4, occ_block=BLOCK)
    grid, measured = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu"), []

    def ball(x):
        measured.append(x.clone())
        return ball_sigma(x, 1.0)

    for it in range(1, 4):
        ns.update_grid(grid, ball, it, cfg)
    assert not measured and grid.occupied.all()
    ns.update_grid(grid, ball, 4, cfg)
    assert swept(grid, torch.cat(measured)) is not None
    near, far = cell_corner_distances(8 // BLOCK, 1.5)  # of the blocks
    block, _ = blocks(grid)
    assert grid.occupied[(far < 1.0)[block]].all() and not grid.occupied[(near > 1.0)[block]].any()
    assert grid.occupied.any() and not grid.occupied.all()


def test_by_default_every_sweep_measures_a_point_in_every_cell():
    cfg = scene_config(occ_res=8, occ_warmup=2)
    grid, measured = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu"), []
    for k in range(ns.SWEEPS * ns.SWEEP_EVERY):
        measured.clear()
        ns.update_grid(
            grid, lambda x: measured.append(x) or ball_sigma(x, 1.0), cfg.occ_warmup + k * cfg.occ_every, cfg
        )
        cells = sorted(grid.cell(torch.cat(measured)).tolist())
        assert (cells == list(range(8**3))) == (k % ns.SWEEP_EVERY == 0), k


@pytest.mark.parametrize("white_bkgd", [True, False])
def test_rays_that_miss_the_box_or_cross_only_empty_cells_are_not_evaluated(white_bkgd):
    grid = ball_grid(ball_sigma)
    rays_o = torch.tensor([[0.0, 0.0, 4.0], [1.2, 0.0, 4.0], [0.0, -1.0, 4.0], [3.0, 3.0, 3.0]])
    rays_d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 1.0, 1.0]])
    # misses the box | crosses it beside the ball | passes below the ball | points away
    coarse, fine = Field(ball_sigma), Field(ball_sigma)
    out = render(coarse, fine, rays_o, rays_d, 16, 16, grid, white_bkgd=white_bkgd)
    assert coarse.count == 0 and fine.count == 0
    bg = 1.0 if white_bkgd else 0.0
    for k in ("rgb", "rgb_c"):
        assert torch.equal(out[k], torch.full((4, 3), bg))
    assert torch.equal(out["acc"], torch.zeros(4)) and torch.equal(out["depth"], torch.zeros(4))
    # and beside them, a ray through the ball is rendered
    rays_o, rays_d = (
        torch.cat([rays_o, torch.tensor([[0.0, 0.0, 4.0]])]),
        torch.cat([rays_d, torch.tensor([[0.0, 0.0, -1.0]])]),
    )
    out = render(coarse, fine, rays_o, rays_d, 16, 16, grid, white_bkgd=white_bkgd)
    assert torch.equal(out["rgb"][:4], torch.full((4, 3), bg))
    assert out["acc"][4] > 0.999 and out["depth"][4] == pytest.approx(3.5, abs=0.25)
    torch.testing.assert_close(out["rgb"][4], torch.tensor([0.2, 0.5, 0.8]), atol=1e-3, rtol=0)


def test_march_measures_the_occupied_length_of_each_ray():
    """A 2^3 grid over [-1, 1]^3 with only the cell x, y, z > 0 occupied: a ray along x at
    y = z = 0.5 spends exactly 1 of its 2 units inside it, a ray at y = -0.5 none."""
    grid = ns.OccupancyGrid(1.0, 2, "cpu")
    grid.occupied = grid.cell(torch.tensor([[0.5, 0.5, 0.5]])) == torch.arange(8)
    rays_o = torch.tensor([[-3.0, 0.5, 0.5], [-3.0, -0.5, 0.5]])
    rays_d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    z, s, cells = grid.march(rays_o, rays_d, torch.full((2, 1), 2.0), torch.full((2, 1), 4.0))
    assert z.shape == s.shape == (2, 2 + 3 * 3)  # the ends, 3 faces an axis: x = -1, 0, 1 (y, z: at near, uncrossed)
    assert torch.equal(cells, grid.cell(rays_o[:, None] + rays_d[:, None] * (z[:, 1:] + z[:, :-1])[..., None] / 2))
    torch.testing.assert_close(z[:, [0, -1]], torch.tensor([[2.0, 4.0], [2.0, 4.0]]))
    assert (torch.diff(z) >= 0).all() and torch.isin(torch.tensor(3.0), z[0])  # it is cut at the face x = 0
    torch.testing.assert_close(s[:, -1], torch.tensor([1.0, 0.0]))
    # the clock stands still over the empty half (z < 3) and runs at z's pace over the other
    torch.testing.assert_close(s[0], (z[0] - 3.0).clamp(min=0.0))


def test_packed_evaluates_exactly_the_selected_points_in_padded_batches():
    torch.manual_seed(0)
    net = ns.NeRF(L_pos=2, L_dir=1, D=3, W=16, skip=0)
    R, N = 37, 11
    pts, viewdirs = torch.randn(R * N, 3), F.normalize(torch.randn(R, 3), dim=-1)
    flat = torch.randperm(R * N)[:300].sort().values
    sizes = []
    hook = net.register_forward_pre_hook(lambda m, a: sizes.append(a[0].shape[0]))
    got = ns.packed(net, pts, viewdirs, flat, N)
    hook.remove()
    assert sizes == [1024]
    torch.testing.assert_close(got, net(pts[flat], viewdirs[flat // N]))


def test_last_interval_is_infinite_until_the_grid_excludes_a_cell():
    """Fog of density 0.2 fills the box. A grid that holds only the cube [-0.75, 0.75]^3 of
    its 16^3 cells ends the last interval at the cube's back face: rays along z through the
    cube have acc = 1 - exp(-0.2 * 1.5), up to the stretch before the first (stratified)
    sample. A grid not yet measured excludes nothing: the last interval is the paper's
    infinite one, and the fog makes every ray opaque."""

    def fog(x):
        return torch.where((x.abs() <= 1.5).all(-1), 0.2, 0.0)

    rays_o = torch.tensor([[0.1, 0.2, 4.0], [-0.5, 0.3, 4.0], [0.6, -0.6, 4.0]])
    rays_d = torch.tensor([[0.0, 0.0, -1.0]]).expand(3, 3)
    fresh, cube = ns.OccupancyGrid(1.5, 16, "cpu"), ns.OccupancyGrid(1.5, 16, "cpu")
    inside = (torch.arange(16) >= 4) & (torch.arange(16) < 12)
    cube.occupied = (inside[:, None, None] & inside[None, :, None] & inside[None, None, :]).flatten()
    torch.manual_seed(0)
    for grid, acc, atol in ((cube, 1 - math.exp(-0.2 * 1.5), 1e-2), (fresh, 1.0, 1e-6)):
        out = render(Field(fog), Field(fog), rays_o, rays_d, 16, 32, grid, training=True)
        torch.testing.assert_close(out["acc"], torch.full((3,), acc), atol=atol, rtol=0)
        torch.testing.assert_close(
            out["rgb"],
            torch.tensor([0.2, 0.5, 0.8]) * out["acc"][:, None] + (1 - out["acc"][:, None]),
            atol=1e-5,
            rtol=0,
        )


def test_samples_lie_only_in_occupied_cells_and_match_the_masked_field():
    """Every coarse sample of a ray that crosses the ball's cells lies in an occupied cell;
    the render equals a dense uniform render of the grid-masked field on the clipped rays."""
    grid = ball_grid(ball_sigma)
    rays_o, rays_d = camera_rays(32, 32, focal=16.0)  # wide: some rays miss the box
    coarse, fine = Field(ball_sigma), Field(ball_sigma)
    out = render(coarse, fine, rays_o, rays_d, 32, 32, grid, T_min=0.0)

    t_in, t_out = ns.ray_box(rays_o, rays_d, grid.bound)
    near, far = t_in.clamp(min=2.0), t_out.clamp(max=6.0)
    box = near < far
    assert 0 < box.sum() < len(box)
    crosses = torch.zeros_like(box)
    crosses[box] = grid.march(rays_o[box], rays_d[box], near[box, None], far[box, None])[1][:, -1] > 0
    assert 0 < crosses.sum() < box.sum()
    for net in (coarse, fine):
        assert grid.lookup(net.seen()).all()
    # the clock is read at about a cell per step, so a step's ends may reach into an empty
    # cell (here cells are large beside the ball): most samples are in occupied space, and
    # none outside it is evaluated
    assert 0.7 * 32 * crosses.sum() < coarse.count <= 32 * crosses.sum()
    assert 0.7 * (32 + 32) * crosses.sum() < fine.count <= (32 + 32) * crosses.sum()

    def masked(x):
        return ball_sigma(x) * grid.lookup(x)

    def uniform(n):
        seg = ns.Segments(rays_o[box], rays_d[box], near[box, None], far[box, None])
        return ns.render_rays(Field(masked), Field(masked), seg, n, n, perturb=False)

    ref, same_counts = uniform(512), uniform(32)
    assert (ref["acc"] > 0.99).sum() > 5
    for k in ("rgb", "acc"):
        torch.testing.assert_close(out[k][box], ref[k], atol=2e-3, rtol=0)
    # depth, where a surface is hit: as close to the dense render as the uniform sampler with
    # the same sample counts gets
    on = ref["acc"] > 0.99
    err = (out["depth"][box][on] - ref["depth"][on]).abs().max()
    assert err <= (same_counts["depth"][on] - ref["depth"][on]).abs().max() + 0.01
    assert (out["rgb"][~crosses] == 1.0).all() and (out["acc"][~crosses] == 0).all()


def test_occ_samples_gives_each_ray_samples_by_the_occupied_cells_it_crosses():
    """Fog in a slab 4 cells thick (z in [-0.375, 0.375] of a 16^3 grid over +-1.5, the only cells occupied), crossed
    along z: at occ_samples k a ray takes ceil(4 k) coarse samples (3 to N_coarse, 16) and twice as many fine ones,
    and the networks are queried at exactly those, not at the ones waiting at the far end with empty intervals.
    Where every ray takes N_coarse, the render is occ_samples 0's (the same random draws)."""

    def fog(x):
        return torch.where(x[..., 2].abs() < 0.375, 1.0, 0.0)

    grid = ns.OccupancyGrid(1.5, 16, "cpu")
    z_index = torch.arange(16**3) % 16  # a cell's flat index is (i * 16 + j) * 16 + k, k along z
    grid.occupied = (z_index >= 6) & (z_index < 10)
    xy = torch.stack(torch.meshgrid(torch.linspace(-1, 1, 5), torch.linspace(-1, 1, 5), indexing="ij"), -1)
    rays_o = torch.cat([xy.reshape(-1, 2), torch.full((25, 1), 4.0)], -1)
    rays_d = torch.tensor([[0.0, 0.0, -1.0]]).expand(25, 3)
    renders = {}
    for k, n in ((0.5, 3), (1.0, 4), (2.0, 8), (8.0, 16), (0.0, 16)):
        coarse, fine = Field(fog), Field(fog)
        torch.manual_seed(0)
        renders[k] = render(coarse, fine, rays_o, rays_d, 16, 32, grid, training=True, occ_samples=k)
        assert (coarse.count, fine.count) == (25 * n, 25 * 3 * n), k
    for key in ("rgb_c", "rgb", "acc"):
        torch.testing.assert_close(renders[8.0][key], renders[0.0][key], atol=1e-6, rtol=0)


def test_occupancy_render_agrees_with_the_uniform_render_and_the_closed_form():
    """A ball of radius 0.6, density 100 and constant colour: a ray at distance b from its
    centre has acc = 1 - exp(-100 * 2 sqrt(0.36 - b^2)). The grid is measured four times, as
    training does, so that its running maximum also holds the cells the ball only grazes."""

    def ball(x):
        return ball_sigma(x, 0.6, 100.0)

    rays_o, rays_d = camera_rays(24, 24, focal=30.0)
    cfg = scene_config(N_coarse=64, N_fine=128, sampler="occupancy", occ_res=64)
    grid = ball_grid(ball, res=cfg.occ_res, updates=4)
    assert 0.01 < grid.occupied.float().mean() < 0.1
    renders, counts = {}, {}
    for name, g in (("uniform", None), ("occupancy", grid)):
        coarse, fine = Field(ball), Field(ball)
        renders[name] = ns.render_batch(
            {"coarse": coarse, "fine": fine}, rays_o, rays_d, ns.unit(rays_d), ns.sampling(cfg), g
        )
        counts[name] = coarse.count + fine.count
    dirs = rays_d / rays_d.norm(dim=-1, keepdim=True)
    b2 = (rays_o * rays_o).sum(-1) - (rays_o * dirs).sum(-1) ** 2
    acc = 1 - torch.exp(-100 * 2 * (0.36 - b2).clamp(min=0).sqrt())
    assert (acc > 0.5).sum() > 40 and (acc < 0.5).sum() > 400
    exact = torch.tensor([0.2, 0.5, 0.8]) * acc[:, None] + (1 - acc[:, None])
    uni, occ = renders["uniform"]["rgb"], renders["occupancy"]["rgb"]
    assert ns.psnr(occ, uni) > 35 and ns.psnr(occ, exact) > 35 and ns.psnr(uni, exact) > 35, (
        ns.psnr(occ, uni),
        ns.psnr(occ, exact),
        ns.psnr(uni, exact),
    )
    assert (occ - uni).abs().max() < 0.02
    assert counts["occupancy"] < 0.1 * counts["uniform"], counts


def test_rendering_stops_rays_behind_an_opaque_surface_and_training_does_not():
    """Rendering (T_min > 0) stops each ray at the front of an opaque ball, with the colour
    and depth of the full render; T_min = 0 renders it whole, and training (stratified
    samples, gradients) queries every occupied sample whatever T_min says."""

    def opaque(x):
        return ball_sigma(x, 0.5, 1000.0)

    grid = ball_grid(opaque)
    rays_o = torch.tensor([[0.0, 0.0, 4.0]]).expand(9, 3)
    rays_d = torch.stack([torch.tensor([0.05 * a, 0.05 * b, -1.0]) for a in (-1, 0, 1) for b in (-1, 0, 1)])
    runs = {}
    for name, T_min, training in (("full", 0.0, False), ("early", 1e-4, False), ("train", 1e-4, True)):
        coarse, fine = Field(opaque), Field(opaque)
        runs[name] = render(coarse, fine, rays_o, rays_d, 64, 128, grid, training=training, T_min=T_min), coarse, fine
    (full, c0, f0), (early, c1, f1), (_, c2, f2) = runs["full"], runs["early"], runs["train"]
    assert (full["acc"] > 0.999).all()
    torch.testing.assert_close(early["rgb"], full["rgb"], atol=1e-3, rtol=0)
    torch.testing.assert_close(early["depth"], full["depth"], atol=1e-2, rtol=0)
    assert c1.count < c0.count and f1.count < f0.count
    # every ray stops at the front of the ball: nothing is queried in its back half
    for net in (c1, f1):
        assert (net.seen()[:, 2] > -0.1).all()
    for net in (c0, f0, c2, f2):
        assert (net.seen()[:, 2] < -0.1).sum() > 9 * 3


def test_grid_schedule_and_checkpoints(builtin_root, tmp_path):
    """Measured first at occ_warmup, then every occ_every, into every checkpoint: the mask saved with
    its densities (a mask left from the update before, e.g. classified before the new measurements
    were folded in, fails)."""
    cfg = occ_config(builtin_root, tmp_path)
    ns.train(cfg)
    grids = {it: torch.load(tmp_path / "run" / f"ckpt_{it:06d}.pt", weights_only=True)["grid"] for it in range(1, 9)}
    for it in range(1, 4):  # before occ_warmup: not measured, every cell occupied
        assert grids[it]["occupied"].all() and (grids[it]["density"] == 0).all()
    g4 = grids[4]
    assert (g4["bound"], g4["cells"]) == (1.5, 16)
    assert (g4["density"] > 0).any() and not g4["occupied"].all() and g4["occupied"].any()
    for it in range(4, 9):  # each checkpoint's mask is the one its densities give, not an earlier update's
        grid = ns.OccupancyGrid(1.5, 16, "cpu")
        grid.density.copy_(grids[it]["density"])  # the mask is left as built: the update must make it
        grid.seen.copy_(grids[it]["seen"])
        grid.update(torch.zeros(0, dtype=torch.long), torch.zeros(0), 1.0, cfg.occ_thresh, cfg.occ_sight)  # classify
        assert torch.equal(grid.occupied, grids[it]["occupied"]), it
    for a, b, changed in ((4, 5, False), (5, 6, True), (6, 7, False), (7, 8, True)):  # every occ_every
        assert torch.equal(grids[a]["density"], grids[b]["density"]) != changed, (a, b)


def exact_occupied_length(grid, rays_o, rays_d, near, far, chunk=50):
    """Each ray's length through the grid's occupied cells within [near, far] ([R, 1]): the sum of its exact chords
    through every occupied cell (slab method, in float64: max(0, min of the exits - max of the entries))."""
    n, size = grid.cells, 2 * grid.bound / grid.cells
    ijk = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)[grid.occupied]
    lo, hi = (ijk * size - grid.bound).double(), ((ijk + 1) * size - grid.bound).double()
    exact = torch.zeros(len(rays_o), dtype=torch.float64)
    for k in range(0, len(rays_o), chunk):
        o, d = rays_o[k : k + chunk, None].double(), rays_d[k : k + chunk, None].double()
        t1, t2 = (lo - o) / d, (hi - o) / d
        enter = torch.maximum(torch.minimum(t1, t2).amax(-1), near[k : k + chunk].double())
        leave = torch.minimum(torch.maximum(t1, t2).amin(-1), far[k : k + chunk].double())
        exact[k : k + chunk] = ((leave - enter).clamp(min=0) * d.norm(dim=-1)).sum(-1)
    return exact


def lego_rays(n, seed=0):
    """n rays through the middle of 100x100 images from lego's cameras (radius 4, above the ground)."""
    g = torch.Generator().manual_seed(seed)
    theta, phi = torch.rand(n, generator=g) * 360, -torch.rand(n, generator=g) * 80
    c2w = torch.stack([pose_spherical(float(a), float(b), 4.0) for a, b in zip(theta, phi)])
    i, j = 20 + torch.rand(n, generator=g) * 60, 20 + torch.rand(n, generator=g) * 60
    return ns.pixel_rays(i, j, (138.9, 138.9), (50.0, 50.0), c2w)


def test_the_march_skips_no_occupied_length_of_a_one_cell_shell():
    """A shell one cell thick (the cells whose centre lies within half a cell of radius 1.1) at 128^3,
    and 1,000 rays of lego's cameras: the clock's occupied length of each ray is the sum of its exact
    chords through the shell's cells; no ray that crosses the shell misses it. Steps a cell and more
    long, classified by their midpoints, skip 12% of the length."""
    cells, bound = 128, 1.5
    grid = ns.OccupancyGrid(bound, cells, "cpu")
    size = 2 * bound / cells
    ijk = torch.stack(torch.meshgrid(*[torch.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    grid.occupied = (((ijk + 0.5) * size - bound).norm(dim=-1) - 1.1).abs() < size / 2
    rays_o, rays_d = lego_rays(1000)
    t_in, t_out = ns.ray_box(rays_o, rays_d, bound)
    near, far = t_in.clamp(min=2.0)[:, None], t_out.clamp(max=6.0)[:, None]
    _, s, _ = grid.march(rays_o, rays_d, near, far)
    exact = exact_occupied_length(grid, rays_o, rays_d, near, far)
    marched = s[:, -1].double() * rays_d.double().norm(dim=-1)
    crossing = exact > 0
    assert crossing.sum() > 500
    torch.testing.assert_close(marched, exact, atol=1e-4, rtol=1e-4)
    assert (marched[crossing] > 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_the_march_over_any_stretch_of_a_ray_measures_its_occupied_length(seed):
    """The march cuts each ray only at the faces between its own near and far (as many on each as on the
    longest): on stretches of every length inside the box, starting and ending anywhere (in a cell, on a
    face), in all directions, through 10% of 32^3 cells at random, the clock's length is the exact one."""
    g = torch.Generator().manual_seed(seed)
    grid = ns.OccupancyGrid(1.5, 32, "cpu")
    grid.occupied = torch.rand(32**3, generator=g) < 0.1
    rays_o = torch.rand(600, 3, generator=g) * 2.4 - 1.2  # inside the box
    rays_d = F.normalize(torch.randn(600, 3, generator=g), dim=-1)
    rays_d[:100, 0] = 0.0  # along the faces' planes of an axis
    t_in, t_out = ns.ray_box(rays_o, rays_d, 1.5)
    a, b = torch.rand(2, 600, generator=g).sort(0).values * (t_out - t_in) + t_in
    face = ((rays_o[:, 0] + a * rays_d[:, 0] + 1.5) * (32 / 3)).ceil().clamp(0, 32)  # an x face near a
    on_face = (torch.linspace(-1.5, 1.5, 33)[face.long()] - rays_o[:, 0]) / rays_d[:, 0]
    a[200:300] = torch.where((a <= on_face) & (on_face < b), on_face, a)[200:300]  # some start on a face
    assert ((a == on_face)[200:300]).sum() > 30
    near, far = a[:, None], torch.where(torch.arange(600) % 7 == 0, a + 1e-3, b)[:, None]  # some very short
    t, s, _ = grid.march(rays_o, rays_d, near, far)
    assert (t.diff(dim=-1) >= 0).all()
    torch.testing.assert_close(t[:, [0, -1]], torch.cat([near, far], -1))
    marched = s[:, -1].double() * rays_d.double().norm(dim=-1)
    torch.testing.assert_close(marched, exact_occupied_length(grid, rays_o, rays_d, near, far), atol=1e-5, rtol=1e-4)


def test_the_coarse_grid_is_occupied_where_any_of_its_cells_is():
    grid = ns.OccupancyGrid(1.5, 16, "cpu")
    grid.occupied = torch.zeros(16**3, dtype=torch.bool)
    grid.occupied[[0, (3 * 16 + 12) * 16 + 5, (15 * 16 + 15) * 16 + 15]] = True
    coarse = grid.coarser(4)
    assert (coarse.bound, coarse.cells) == (1.5, 4)
    assert coarse.occupied.nonzero()[:, 0].tolist() == [0, (0 * 4 + 3) * 4 + 1, 63]


@pytest.mark.parametrize("cells", [128, 60])  # 60: not divisible by CULL, nothing culled
def test_rendering_culls_rays_by_the_coarse_grid_and_keeps_the_clock(cells):
    """Rendering's segments (the coarse grid first) against training's (every ray through the box), on lego's rays
    and a shell: the same rays, and at each of their samples (evenly on the clock) the same t."""
    grid = ns.OccupancyGrid(1.5, cells, "cpu")
    ijk = torch.stack(torch.meshgrid(*[torch.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    grid.occupied = (((ijk + 0.5) * (3 / cells) - 1.5).norm(dim=-1) - 0.8).abs() < 0.1
    rays_o, rays_d = lego_rays(2000, seed=1)
    rays_d = rays_d * torch.linspace(0.5, 1.5, 2000)[:, None]  # t in units of d
    viewdirs = F.normalize(rays_d, dim=-1)
    idx_train, train, _ = grid.segments(rays_o, rays_d, viewdirs, 2.0, 6.0, training=True)
    idx_render, render, _ = grid.segments(rays_o, rays_d, viewdirs, 2.0, 6.0)
    assert torch.equal(idx_train, idx_render) and 200 < len(idx_render) < 2000
    s = render.s_far * torch.linspace(0, 1, 65)  # rendering's samples from the first to the last
    assert torch.equal(render.s_far, train.s_far)
    torch.testing.assert_close(ns.interp(s, render.s_knots, render.t_knots), ns.interp(s, train.s_knots, train.t_knots))
    if cells % ns.CULL == 0:  # cut at the faces between the first and last occupied cells of the coarse grid only
        assert render.t_knots.shape[1] < 0.7 * train.t_knots.shape[1]


def test_a_cell_measured_twice_in_one_update_keeps_the_larger_measurement_in_any_order():
    """Updates draw random and occupied cells, so one cell can come twice: it keeps its decayed density
    or the larger of its measurements, whichever order they come in (last-write-wins takes the
    later one: the grids of two processes could then differ)."""
    for order in ([0, 1, 2, 3], [1, 0, 3, 2], [3, 2, 1, 0]):
        grid = ns.OccupancyGrid(1.0, 2, "cpu")
        grid.density[5] = 10.0
        ids, sigma = torch.tensor([3, 3, 5, 5]), torch.tensor([7.0, 2.0, 1.0, 4.0])
        grid.update(ids[order], sigma[order], decay=0.5, thresh=0.01, sight=0.05)
        assert grid.density[[3, 5]].tolist() == [7.0, 5.0], order  # 5: its decayed 10 beats 1 and 4


@pytest.mark.parametrize("cells", [1, 3, 16])
def test_the_grid_is_full_only_while_every_cell_is_occupied(cells):
    grid = ns.OccupancyGrid(1.5, cells, "cpu")
    assert grid.full()
    for k in (0, cells**3 // 2, cells**3 - 1):  # the first, the middle and the last cell empty
        grid.occupied = torch.ones(cells**3, dtype=torch.bool)
        grid.occupied[k] = False
        assert not grid.full()
    grid.occupied = torch.zeros(cells**3, dtype=torch.bool)
    assert not grid.full()
    assert not ns.OccupancyGrid(1.5, 16, "cpu", ball=True).full()  # its corners lie outside the ball


def test_measurements_do_not_depend_on_the_chunk():
    """The same points measured 16,384, 100 or 7 at a pass (the last pass short): the same sigma, each at a point
    in its own cell and in the order of the cells asked for."""
    torch.manual_seed(0)
    net, grid = ns.NeRF(L_pos=2, L_dir=1, D=3, W=16, skip=0), ns.OccupancyGrid(1.5, 8, "cpu")
    ids = torch.randint(8**3, (1000,))
    sigma = {}
    for chunk in (16384, 100, 7):
        torch.manual_seed(1)  # the same random points in the cells
        sigma[chunk] = grid.measure(net.density, ids, chunk)
    torch.testing.assert_close(sigma[100], sigma[16384])
    torch.testing.assert_close(sigma[7], sigma[16384])
    assert (sigma[16384] > 0).any() and (sigma[16384] == 0).any()  # ReLU'd
    assert torch.equal(grid.measure(lambda x: grid.cell(x).float(), ids, 7), ids.float())


def test_see_notes_the_transmittance_each_ray_enters_each_cell_with():
    """A ray along x through 4 cells of 1 (entries at t = 1, 2, 3, 4) with samples at t = 1.5, 2.5, 3.5
    weighing 0.2, 0.5, 0.1: it enters them with T = 1, 0.8, 0.3 and 1 - 0.8 = 0.2; a second ray, with no
    samples, enters the cells of its row with T = 1; a cell keeps the largest T it was entered with."""
    grid = ns.OccupancyGrid(2.0, 4, "cpu")
    grid.seen.zero_()
    rays_o, rays_d = torch.tensor([[-3.0, 0.5, 0.5], [-3.0, -0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]] * 2)
    t, _, cells = grid.march(rays_o, rays_d, torch.full((2, 1), 1.0), torch.full((2, 1), 5.0))
    grid.see(*ns.sight(cells[:1], t[:1], torch.tensor([[1.5, 2.5, 3.5]]), torch.tensor([[0.2, 0.5, 0.1]])))
    row = lambda j: grid.seen.view(4, 4, 4)[:, j, 2]  # noqa: E731
    torch.testing.assert_close(row(2), torch.tensor([1.0, 0.8, 0.3, 0.2]))
    assert grid.seen.count_nonzero() == 4
    grid.seen.view(4, 4, 4)[1, 1, 2] = 0.4  # a record decayed: the ray with T = 1 renews it
    grid.see(*ns.sight(cells[:0], t[:0], torch.zeros(0, 3), torch.zeros(0, 3), missed=cells[1:]))
    assert row(1).tolist() == [1.0] * 4 and grid.seen.count_nonzero() == 8
    grid.see(*ns.sight(cells[:1], t[:1], torch.tensor([[1.5, 2.5, 3.5]]), torch.ones(1, 3)))
    torch.testing.assert_close(row(2), torch.tensor([1.0, 0.8, 0.3, 0.2]))  # the larger stays


@pytest.mark.parametrize(
    "sight, decay, kept",
    [(0.05, 1.0, [True] * 4), (0.25, 1.0, [True, True, True, False]), (0.25, 0.5, [True, True, False, False])],
)
def test_a_dense_cell_is_occupied_only_if_a_ray_entered_it_lately_with_T_at_least_sight(sight, decay, kept):
    """The row the rays above entered with T 1, 0.8, 0.3, 0.2, every cell dense: those entered with T >= sight stay,
    after the record's decay (0.5: 0.5, 0.4, 0.15, 0.1); the cells no ray entered go."""
    grid = ns.OccupancyGrid(2.0, 4, "cpu")
    grid.seen.zero_()
    rays_o, rays_d = torch.tensor([[-3.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]])
    t, _, cells = grid.march(rays_o, rays_d, torch.full((1, 1), 1.0), torch.full((1, 1), 5.0))
    grid.see(*ns.sight(cells, t, torch.tensor([[1.5, 2.5, 3.5]]), torch.tensor([[0.2, 0.5, 0.1]])))
    grid.density.fill_(100.0)
    grid.update(torch.zeros(0, dtype=torch.long), torch.zeros(0), decay=decay, thresh=0.05, sight=sight)
    assert grid.occupied.view(4, 4, 4)[:, 2, 2].tolist() == kept and grid.occupied.count_nonzero() == sum(kept)


def half_space(z_front):
    """Opaque (sigma 1000) below z = z_front, empty above."""
    return lambda x: torch.where(x[..., 2] < z_front, 1000.0, 0.0)


def test_cells_only_rays_past_an_opaque_surface_reach_leave_the_grid_and_come_back_in_sight():
    """Rays straight down onto solid ground (6^3 cells of 0.5 over +-1.5, the ground z < 0): the grid keeps
    only the layer of cells they enter with T near 1 (k = 2), not the cells beneath it, which no ray enters
    with T >= thresh (before: the whole solid, 3 layers). When the top layer goes, the layer under it comes
    back in sight (rays that cross no occupied cell see theirs, with T = 1); rendering sees nothing."""
    xy = torch.linspace(-1.375, 1.375, 12)
    rays_o = torch.stack([*torch.meshgrid(xy, xy, indexing="ij"), torch.full((12, 12), 4.0)], -1).reshape(-1, 3)
    rays_d = torch.tensor([0.0, 0.0, -1.0]).expand_as(rays_o)
    grid, ids = ns.OccupancyGrid(1.5, 6, "cpu"), torch.arange(6**3)

    def layers():  # each layer of cells (k): wholly occupied, and partly
        occ = grid.occupied.view(6, 6, 6)
        return occ.all(1).all(0).tolist(), occ.any(1).any(0).tolist()

    def train(sigma_fn, rounds):
        for _ in range(rounds):
            out = render(Field(sigma_fn), Field(sigma_fn), rays_o, rays_d, 16, 32, grid, training=True)
            grid.see(*out["sight"])  # as a training step notes what its rays saw
            grid.update(ids, grid.measure(sigma_fn, ids), decay=0.5, thresh=0.05, sight=0.05)

    train(half_space(0.0), 1)
    assert layers() == ([True] * 3 + [False] * 3, [True] * 3 + [False] * 3)  # every cell still in sight
    train(half_space(0.0), 8)  # the first T = 1 of every cell fades: 0.5^8 < 0.05
    assert layers() == ([False, False, True] + [False] * 3,) * 2
    before = grid.seen.clone()
    out = render(Field(half_space(0.0)), Field(half_space(0.0)), rays_o, rays_d, 16, 32, grid)
    assert torch.equal(grid.seen, before) and "sight" not in out  # rendering records nothing
    train(half_space(-0.5), 16)  # the top layer's density fades; rays cross it unstopped to the next one
    assert layers() == ([False, True] + [False] * 4,) * 2
    grid.density.view(6, 6, 6)[:, :, 1] = 0.0  # the next goes too: no ray crosses an occupied cell ...
    grid.update(torch.zeros(0, dtype=torch.long), torch.zeros(0), decay=1.0, thresh=0.05, sight=0.05)
    assert not grid.occupied.any()
    train(half_space(-1.0), 1)
    assert layers() == ([True] + [False] * 5,) * 2  # ... and the last layer comes back in sight
