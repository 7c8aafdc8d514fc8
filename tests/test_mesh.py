"""mesh.py: marching cubes on fields with known answers, slabs, the PLY writer, the command line."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import mesh
from data import scenes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BOX = ([-1.0] * 3, [1.0] * 3)


def grid(n, lo=BOX[0], hi=BOX[1]):
    """The points of an n^3 (or n = (X, Y, Z)) grid over [lo, hi], [X, Y, Z, 3], as marching_cubes places them."""
    n = (n,) * 3 if isinstance(n, int) else n
    return torch.stack(torch.meshgrid(*(torch.linspace(lo[a], hi[a], n[a]) for a in range(3)), indexing="ij"), -1)


def sphere(n, r):
    return r - grid(n).norm(dim=-1)


def torus(n, R, r):
    p = grid(n)
    return r - torch.stack([p[..., :2].norm(dim=-1) - R, p[..., 2]], -1).norm(dim=-1)


def measure(verts, faces):
    """Area, signed volume (positive: normals outward), and the Euler characteristic V - E + F;
    asserts first that the mesh is closed and oriented: each directed edge in exactly one face and
    its reverse in exactly one other, so each undirected edge is in exactly two."""
    assert len(faces) and faces.min() >= 0 and faces.max() < len(verts)
    directed = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key, reverse = directed[:, 0] * len(verts) + directed[:, 1], directed[:, 1] * len(verts) + directed[:, 0]
    assert len(torch.unique(key)) == len(key), "a directed edge in two faces: orientation flips or a non-manifold edge"
    assert torch.isin(reverse, key).all(), "an edge in one face only: a hole"
    assert len(torch.unique(faces.flatten())) == len(verts), "a vertex in no face"
    a, b, c = (verts[faces[:, i]].double() for i in range(3))
    area = torch.linalg.cross(b - a, c - a).norm(dim=-1).sum().item() / 2
    volume = (a * torch.linalg.cross(b, c)).sum().item() / 6
    return area, volume, len(verts) - len(key) // 2 + len(faces)


def test_sphere_64_is_closed_outward_with_area_and_volume_within_1_percent():
    r = 0.7  # 64^3 samples over [-1, 1]^3: 22 cells across a radius
    verts, faces = mesh.marching_cubes(sphere(64, r), 0.0, *BOX)
    assert verts.dtype == torch.float32 and faces.dtype == torch.int64 and verts.shape[1] == faces.shape[1] == 3
    area, volume, euler = measure(verts, faces)
    assert euler == 2
    assert area == pytest.approx(4 * math.pi * r**2, rel=0.01)  # measured -0.06%
    assert volume == pytest.approx(4 / 3 * math.pi * r**3, rel=0.01)  # measured -0.12%
    # vertices on the sphere (linear interpolation of r - |x| along a cell edge h = 2/63: O(h^2 / r)),
    # and the vertex normals point away from the centre
    assert (verts.norm(dim=-1) - r).abs().max() < 1e-3
    assert (mesh.vertex_normals(verts, faces) * verts / verts.norm(dim=-1, keepdim=True)).sum(-1).min() > 0.95


def test_torus_64_has_euler_0_and_area_volume_within_1_percent():
    R, r = 0.6, 0.3  # 64^3 samples over [-1, 1]^3: 9.5 cells across the tube's radius
    area, volume, euler = measure(*mesh.marching_cubes(torus(64, R, r), 0.0, *BOX))
    assert euler == 0
    assert area == pytest.approx(4 * math.pi**2 * R * r, rel=0.01)  # measured -0.07%
    assert volume == pytest.approx(2 * math.pi**2 * R * r**2, rel=0.01)  # measured -0.23%


def test_noise_with_every_ambiguity_is_closed_oriented_and_the_same_in_slabs():
    # random values: ambiguous faces (inside corners diagonally opposite) in every grid; an outside
    # border closes the surface, so every edge must be in exactly two faces
    g = torch.Generator().manual_seed(0)
    cases = set()
    for _ in range(5):
        values = torch.rand(12, 12, 12, generator=g) - 0.5
        values[[0, -1]] = values[:, [0, -1]] = values[:, :, [0, -1]] = -1
        verts, faces = mesh.marching_cubes(values, 0.0, [0.0] * 3, [1.0] * 3)
        _, volume, _ = measure(verts, faces)
        assert volume > 0
        for slab in (1, 4):
            v, f = mesh.marching_cubes(values, 0.0, [0.0] * 3, [1.0] * 3, slab=slab)
            assert torch.equal(v, verts) and torch.equal(f, faces)
        inside = (values > 0).long()
        code = sum(inside[dx : dx + 11, dy : dy + 11, dz : dz + 11] << c for c, (dx, dy, dz) in enumerate(mesh.CORNERS))
        cases |= set(code.flatten().tolist())
    assert len(cases) == 256  # every case of the table was in a closed surface, each ambiguous one included


def test_empty_and_full_fields_give_no_faces():
    cases = [
        (torch.zeros(8, 8, 8), 0.5),
        (torch.ones(8, 8, 8), 0.5),
        (torch.zeros(8, 8, 8), 0.0),
        (torch.ones(1, 5, 5), 0.5),
    ]
    cases += [(sphere(16, 0.5), 2.0), (sphere(16, 0.5), -5.0)]  # the level above every value, below every value
    for values, level in cases:
        verts, faces = mesh.marching_cubes(values, level, *BOX)
        assert verts.shape == (0, 3) and faces.shape == (0, 3)


def test_slabs_give_the_same_mesh():
    values = torch.stack([sphere(40, 0.55), torus(40, 0.6, 0.25)]).amax(0)  # a ball through a ring
    lo, hi = [-1.0, -0.5, 0.0], [1.0, 0.5, 2.0]
    whole = mesh.marching_cubes(values, 0.0, lo, hi, slab=39)
    for slab in (1, 3, 7, None):
        verts, faces = mesh.marching_cubes(values, 0.0, lo, hi, slab=slab)
        # the same vertex set and the same faces as coordinates, whatever the numbering...
        assert torch.equal(torch.unique(verts, dim=0), torch.unique(whole[0], dim=0))
        assert torch.equal(
            torch.unique(verts[faces].flatten(1), dim=0), torch.unique(whole[0][whole[1]].flatten(1), dim=0)
        )
        # ...and in fact bit for bit
        assert torch.equal(verts, whole[0]) and torch.equal(faces, whole[1])


def test_grid_values_in_chunks_equals_a_direct_evaluation():
    lo, hi, shape = [-1.0, 0.0, 2.0], [1.0, 3.0, 2.5], (7, 5, 6)
    seen = []

    def fn(p):
        seen.append(len(p))
        return p[:, 0] * 3 + p[:, 1] ** 2 - torch.sin(p[:, 2])

    values = mesh.grid_values(fn, lo, hi, shape, chunk=50)
    assert values.shape == shape and values.dtype == torch.float32
    assert max(seen) == 50 and sum(seen) == 7 * 5 * 6
    assert torch.allclose(values, fn(grid(shape, lo, hi).reshape(-1, 3)).reshape(shape), rtol=0, atol=1e-6)
    assert torch.equal(mesh.grid_values(lambda p: p.norm(dim=-1), *BOX, 9, chunk=64), grid(9).norm(dim=-1))


def read_ply(path):
    """A small binary little-endian PLY reader: (vertex record array, faces [F, 3])."""
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    with open(path, "rb") as f:
        assert f.readline() == b"ply\n" and f.readline() == b"format binary_little_endian 1.0\n"
        elements, line = [], f.readline().split()
        while line != [b"end_header"]:
            if line[0] == b"element":
                elements.append((line[1].decode(), int(line[2]), []))
            elif line[0] == b"property":
                elements[-1][2].append(line[1:])
            line = f.readline().split()
        data = f.read()
    (vname, nv, vprops), (fname, nf, fprops) = elements
    assert (vname, fname) == ("vertex", "face") and fprops == [[b"list", b"uchar", b"int", b"vertex_indices"]]
    vdtype = np.dtype([(name.decode(), types[t.decode()]) for t, name in vprops])
    verts = np.frombuffer(data, vdtype, nv)
    faces = np.frombuffer(data, [("n", "u1"), ("v", "<i4", (3,))], nf, offset=nv * vdtype.itemsize)
    assert (faces["n"] == 3).all() and len(data) == nv * vdtype.itemsize + nf * 13
    return verts, faces["v"]


def test_ply_round_trip(tmp_path):
    verts, faces = mesh.marching_cubes(sphere(12, 0.6), 0.0, *BOX)
    colors = torch.rand(len(verts), 3, generator=torch.Generator().manual_seed(0))
    mesh.write_ply(tmp_path / "a.ply", verts, faces, colors)
    v, f = read_ply(tmp_path / "a.ply")
    assert np.array_equal(np.stack([v["x"], v["y"], v["z"]], -1), verts.numpy()) and np.array_equal(f, faces.numpy())
    rgb = np.stack([v["red"], v["green"], v["blue"]], -1) / 255
    assert np.abs(rgb - colors.numpy()).max() <= 0.5 / 255 + 1e-6
    mesh.write_ply(tmp_path / "b.ply", verts, faces)  # no colours: x y z only
    v, f = read_ply(tmp_path / "b.ply")
    assert v.dtype.names == ("x", "y", "z") and np.array_equal(f, faces.numpy())
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply"]


def test_ply_failing_mid_write_leaves_neither_file_nor_temporary(tmp_path, monkeypatch):
    verts, faces = mesh.marching_cubes(sphere(12, 0.6), 0.0, *BOX)
    temporaries = []

    def fsync(fd):  # the data is written, not yet on disk: the disk fills now
        temporaries.extend(n for n in os.listdir(tmp_path) if n.startswith("."))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mesh.os, "fsync", fsync)
    with pytest.raises(OSError):
        mesh.write_ply(tmp_path / "m.ply", verts, faces)
    assert temporaries == [f".m.{os.getpid()}.tmp.ply"]  # beside it, still a .ply
    assert os.listdir(tmp_path) == []
    (tmp_path / "m.ply").write_bytes(b"old")  # an old mesh stays whole
    with pytest.raises(OSError):
        mesh.write_ply(tmp_path / "m.ply", verts, faces)
    assert os.listdir(tmp_path) == ["m.ply"] and (tmp_path / "m.ply").read_bytes() == b"old"


def test_area_matches_scikit_image():
    skimage = pytest.importorskip("skimage.measure", reason="scikit-image not installed: the cross-check is optional")
    values = sphere(64, 0.7)
    area = measure(*mesh.marching_cubes(values, 0.0, *BOX))[0]
    v, f, _, _ = skimage.marching_cubes(values.numpy(), 0.0, spacing=(2 / 63,) * 3)
    assert area == pytest.approx(skimage.mesh_surface_area(v, f), rel=0.005)


# ----------------------------------------------------------------------------- the command line
def test_missing_checkpoint_is_one_error_line_exit_2(tmp_path):
    p = subprocess.run(
        [sys.executable, os.path.join(ROOT, "mesh.py"), "--checkpoint", str(tmp_path / "none.pt")],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("error: ") and "not found" in p.stderr


def test_absurd_resolution_is_refused_before_anything_is_read_or_allocated(tmp_path, monkeypatch, capsys):
    import nerf_single as ns

    def fail(*a, **k):
        raise AssertionError("the memory check comes first")

    monkeypatch.setattr(ns, "restore", fail)
    monkeypatch.setattr(mesh, "grid_values", fail)
    assert mesh.main(["--checkpoint", str(tmp_path / "none.pt"), "--res", "100000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --res 100000 needs about") and "half" in err


class Ball(torch.nn.Module):
    """A stand-in for the fine NeRF: sigma = 1000 (0.5 - |x|), and a colour that says the view
    direction it was asked about: rgb = (1 + d) / 2."""

    def density(self, x):
        return 1000 * (0.5 - x.norm(dim=-1))

    def forward(self, x, d):
        rgb = ((1 + d) / 2).clamp(1e-4, 1 - 1e-4)
        return torch.cat([torch.log(rgb / (1 - rgb)), self.density(x)[..., None]], -1)


def test_command_line_meshes_a_ball_seen_from_outside(tmp_path, monkeypatch, capsys):
    import nerf_single as ns

    cfg = ns.Config(bound=1.5)
    occ = ns.OccupancyGrid(cfg.bound, 12, "cpu")
    centres = (grid(12, [-1.5 + 0.125] * 3, [1.5 - 0.125] * 3)).reshape(-1, 3)
    occ.occupied = centres.norm(dim=-1) < 0.8  # 6^3 cells, [-0.75, 0.75]^3, around the ball
    monkeypatch.setattr(
        ns, "restore", lambda path: ns.Restored(cfg, {"fine": Ball()}, occ, 7, torch.device("cpu"), None)
    )
    ckpt = str(tmp_path / "latest.pt")
    assert mesh.main(["--checkpoint", ckpt, "--res", "27", "--threshold", "1e6"]) == 2
    err = capsys.readouterr().err
    # the range seen: sigma at the occupied samples, 0 elsewhere (the box has one sample beyond each side)
    x = grid(27, [-0.75 - 1.5 / 24] * 3, [0.75 + 1.5 / 24] * 3).reshape(-1, 3)
    seen = torch.where(occ.lookup(x), Ball().density(x), 0.0)
    assert err.startswith("error: no surface at density 1e+06: ") and err.count("\n") == 1
    assert f"the sampled density runs from {seen.min():.4g} to 500;" in err
    assert mesh.main(["--checkpoint", ckpt, "--res", "27", "--chunk", "1000"]) == 0
    out = capsys.readouterr().out
    v, f = read_ply(tmp_path / "mesh_7.ply")
    assert out.startswith(f"{len(v)} vertices, {len(f)} faces in ") and out.strip().endswith("mesh_7.ply")
    x = np.stack([v["x"], v["y"], v["z"]], -1)
    area, volume, euler = measure(torch.from_numpy(x.copy()), torch.from_numpy(f.astype(np.int64)))
    assert euler == 2 and volume > 0 and np.abs(np.linalg.norm(x, axis=-1) - 0.45).max() < 0.01  # sigma 50 at 0.45
    # each vertex coloured as seen along d = -n: colour 2 rgb - 1 points back to the centre
    d = np.stack([v["red"], v["green"], v["blue"]], -1) / 255 * 2 - 1
    assert (d * -x / np.linalg.norm(x, axis=-1, keepdims=True)).sum(-1).min() > 0.9


# ----------------------------------------------------------------------------- forward-facing scenes (NDC)
class WorldBall(torch.nn.Module):
    """A ball of radius r about the world point c, as a network of a forward-facing scene sees it: at NDC
    points (mesh.from_ndc maps them back), looking along world directions (its colour: (1 + d) / 2)."""

    def __init__(self, c, r, scale):
        super().__init__()
        self.c, self.r, self.scale = torch.tensor(c), r, scale

    def density(self, x):
        return 1000 * (self.r - (mesh.from_ndc(x, self.scale) - self.c).norm(dim=-1))

    def forward(self, x, d):
        rgb = ((1 + d) / 2).clamp(1e-4, 1 - 1e-4)
        return torch.cat([torch.log(rgb / (1 - rgb)), self.density(x)[..., None]], -1)


def test_ndc_points_map_back_to_the_world_points_they_came_from():
    scale = (1.7, 2.3)
    world = torch.rand(1000, 3, dtype=torch.float64) * torch.tensor([4.0, 4.0, -20.0]) + torch.tensor([-2, -2, -1.0])
    x, y, z = world.unbind(-1)  # the appendix's projection, written out: near plane z = -1
    ndc = torch.stack([-scale[0] * x / z, -scale[1] * y / z, 1 + 2 / z], -1)
    torch.testing.assert_close(mesh.from_ndc(ndc, scale), world, rtol=1e-12, atol=1e-12)


def test_a_forward_facing_scene_is_meshed_in_the_world_closed_and_outward(tmp_path):
    """A ball in front of the built-in forward-facing scene's cameras, sampled through NDC: the mesh's
    vertices lie on the world sphere, closed, oriented outward (NDC's map reverses orientation) and
    coloured as seen along -n."""
    import nerf_single as ns
    from data.builtin import prepare as builtin

    cfg = scenes.resolve(ns.Config(scene_dir=builtin.write_forward_scene(str(tmp_path / "s"), 16)))[0]
    scale = scenes.load_views(cfg, "test").camera.ndc
    c, r = (0.1, -0.1, -3.0), 0.5
    restored = ns.Restored(cfg, {"fine": WorldBall(c, r, scale)}, None, 1, torch.device("cpu"), None)
    verts, faces, colors, _ = mesh.checkpoint_mesh(restored, 96, 50.0, 1 << 14)
    area, volume, euler = measure(verts, faces)
    level = r - 0.05  # sigma = 1000 (r - |x - c|) is 50 there
    assert euler == 2 and volume == pytest.approx(4 / 3 * math.pi * level**3, rel=0.02)
    assert ((verts - torch.tensor(c)).norm(dim=-1) - level).abs().max() < 0.01
    n = torch.nn.functional.normalize(verts - torch.tensor(c), dim=-1)
    assert (colors - (1 - n) / 2).abs().max() < 0.05  # seen along d = -n, the outward normal


# ----------------------------------------------------------------------------- contracted scenes
class ContractedBalls(torch.nn.Module):
    """Balls of radius r about world points cs, as a contracted scene's network sees them: at contracted
    points (inverted here: |x| = r^2 / (2r - |x'|) beyond r), its colour (1 + d) / 2."""

    def __init__(self, cs, r, radius):
        super().__init__()
        self.cs, self.r, self.radius = torch.tensor(cs), r, radius

    def density(self, y):
        n = y.norm(dim=-1, keepdim=True).clamp(min=self.radius)
        x = y * (self.radius**2 / (2 * self.radius - n)) / n  # the world point of y (y itself inside the ball)
        return 1000 * (self.r - (x[..., None, :] - self.cs).norm(dim=-1)).amax(-1)

    def forward(self, x, d):
        rgb = ((1 + d) / 2).clamp(1e-4, 1 - 1e-4)
        return torch.cat([torch.log(rgb / (1 - rgb)), self.density(x)[..., None]], -1)


def test_a_contracted_scene_is_meshed_in_the_world_within_the_ball():
    """A ball inside the contraction's radius and one in the shell (5 radii out): the mesh is the first, in
    world units, closed and outward; the background is left out."""
    import nerf_single as ns

    cfg = ns.Config(scene_space="contract", bound=2.0, near=0.05, far=100.0)
    c, r = (0.2, -0.1, 0.1), 0.4
    net = ContractedBalls([c, (5.0, 0.0, 0.0)], r, cfg.bound / 2)
    restored = ns.Restored(cfg, {"fine": net}, None, 1, torch.device("cpu"), None)
    verts, faces, colors, _ = mesh.checkpoint_mesh(restored, 64, 50.0, 1 << 14)
    area, volume, euler = measure(verts, faces)
    level = r - 0.05
    assert euler == 2 and volume == pytest.approx(4 / 3 * math.pi * level**3, rel=0.02)
    assert ((verts - torch.tensor(c)).norm(dim=-1) - level).abs().max() < 0.01
    n = torch.nn.functional.normalize(verts - torch.tensor(c), dim=-1)
    assert (colors - (1 - n) / 2).abs().max() < 0.05


def test_a_contracted_scene_occupied_only_beyond_the_ball_is_an_error_not_an_inverted_box():
    """A grid whose occupied cells all lie beyond radius bound / 2 (in the shell: the world contracted): the box,
    clamped to the ball, would be empty (its low corner above its high one); one MeshError says so."""
    import nerf_single as ns

    cfg = ns.Config(scene_space="contract", bound=2.0, near=0.05, far=100.0, sampler="occupancy", occ_res=16)
    grid = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu", ball=True)
    centres = (torch.cartesian_prod(*[torch.arange(16.0)] * 3) + 0.5) * (2 * cfg.bound / 16) - cfg.bound
    grid.occupied = (centres > cfg.bound / 2).all(-1)  # the shell's corner beyond x, y, z = 1
    net = ContractedBalls([(5.0, 5.0, 5.0)], 0.4, cfg.bound / 2)
    restored = ns.Restored(cfg, {"fine": net}, grid, 1, torch.device("cpu"), None)
    with pytest.raises(mesh.MeshError, match="no occupied cell lies within radius 1"):
        mesh.checkpoint_mesh(restored, 16, 50.0, 1 << 14)


# ----------------------------------------------------------------------------- a trained scene
MESH_RES, LEVEL = 48, 5.0  # samples a side over the occupied box; the density of the surface after a short run


def surface_distance(p):
    """Distance [P] from points [P, 3] (float64) to the nearest surface of the built-in scene's shapes."""
    from data.builtin import prepare as builtin

    d = [((p - torch.tensor(c, dtype=p.dtype)).norm(dim=-1) - r).abs() for c, r, _ in builtin.SPHERES]
    for lo, hi, _ in builtin.BOXES:
        lo, hi = torch.tensor(lo, dtype=p.dtype), torch.tensor(hi, dtype=p.dtype)
        q = (p - (lo + hi) / 2).abs() - (hi - lo) / 2  # the box's signed distance, as |.|
        d.append((q.clamp(min=0).norm(dim=-1) + q.amax(-1).clamp(max=0)).abs())
    return torch.stack(d).amin(0)


@pytest.fixture(scope="module")
def trained_mesh(tmp_path_factory):
    """The built-in scene at 32 px after 500 iterations with the occupancy sampler, 16 + 16 samples, in fp32, on white,
    its mesh at MESH_RES: the scene, vertices, faces, colours and the mesh's cell. Over seeds 0, 1, 2: 89.2-90.6% of
    the vertices within 1.5 cells of the shapes, 94.7-98.2% of the seen surface covered, a colour error of 0.114-0.133
    (after 600 iterations: 90.4-93.1%, 95.4-98.9%, 0.107-0.125; docs/results.md, section 30)."""
    import nerf_single as ns
    from data.builtin import prepare as builtin

    root = tmp_path_factory.mktemp("mesh")
    scene = builtin.write_scene(str(root / "scene"), 32, splits={"train": 40, "val": 1, "test": 1})
    cfg = ns.Config(scene_dir=scene, out_dir=str(root), run_name="run", res=32, W=64, D=4, skip=1, N_coarse=16,
                    N_fine=16, batch_rays=512, lr=5e-3, warmup_iters=30, precrop_iters=0, occ_warmup=100,
                    occ_res=64, n_iters=500, i_print=500, i_test=10**6, i_video=0, i_save=500, device="cpu",
                    precision="fp32", ema_decay=0.99, random_bkgd=False)  # fmt: skip
    ns.train(cfg)
    r = ns.restore(str(root / "run" / "latest.pt"))
    verts, faces, colors, _ = mesh.checkpoint_mesh(r, MESH_RES, LEVEL, 1 << 15)
    n = r.grid.cells
    occ = r.grid.occupied.view(n, n, n).nonzero()
    cell = ((occ.max(0).values - occ.min(0).values + 1) * (2 * r.cfg.bound / n)).max().item() / (MESH_RES - 3)
    return scene, verts.double(), faces, colors.double(), cell


def test_a_trained_scene_is_meshed_on_its_surfaces_and_covers_what_its_views_see(trained_mesh):
    """Within 1.5 mesh cells of the analytic shapes: 88% of the vertices (precision), and 90% of the
    surface points the training views see have a vertex that near (recall): a Chamfer distance both ways."""
    from data.builtin import prepare as builtin

    scene, verts, faces, _, cell = trained_mesh
    near = surface_distance(verts) < 1.5 * cell
    assert near.float().mean() > 0.88, (near.float().mean(), cell)
    meta = json.load(open(os.path.join(scene, "transforms_train.json")))
    seen = []
    for frame in meta["frames"][::4]:
        o, d = builtin.pinhole_rays(
            torch.tensor(frame["transform_matrix"], dtype=torch.float64), 32, 32, meta["fl_x"], (16.0, 16.0)
        )
        t, _, hit = builtin.cast(o, d)
        seen.append((o + t[:, None] * d)[hit][::3])
    seen = torch.cat(seen)
    covered = torch.cdist(seen, verts).amin(-1) < 1.5 * cell
    assert len(seen) > 500 and covered.float().mean() > 0.9, covered.float().mean()


def test_a_trained_scenes_vertex_colours_are_its_diffuse_colours_seen_along_minus_n(trained_mesh):
    """Each vertex's colour against the scene's, seen along d = -n from just outside the vertex, on the
    diffuse shapes the images resolve: the checker sphere and the tiles (the glossy sphere's highlight
    moves; the stripes, 0.1 wide, are a pixel at 32 px)."""
    from data.builtin import prepare as builtin

    _, verts, faces, colors, cell = trained_mesh
    n = mesh.vertex_normals(verts, faces)
    diffuse = dict(spheres=builtin.SPHERES[:1], boxes=builtin.BOXES[:1])
    t, rgb, hit = builtin.cast(verts + 0.1 * n, -n, **diffuse)
    on = hit & ((t - 0.1).abs() < 1.5 * cell)  # the vertex lies on a diffuse shape
    assert on.sum() > 0.3 * len(verts)
    error = (colors[on] - rgb[on]).abs().mean().item()
    assert error < 0.15, error
