"""A trained NeRF's density level set as a coloured triangle mesh (a binary PLY).

    python mesh.py --checkpoint checkpoints/builtin/latest.pt                  # 256^3 samples, sigma = 50
    python mesh.py --checkpoint checkpoints/lego/latest.pt --res 512 --threshold 25 --out lego.ply

The core needs torch and numpy only, and runs on the field's device (CPU, CUDA, MPS):

    values = grid_values(fn, lo, hi, res)               # fn(points [M, 3]) -> [M] on a res^3 grid, in chunks
    verts, faces = marching_cubes(values, level, lo, hi)  # float32 [V, 3] in world units, int64 [F, 3]
    write_ply("mesh.ply", verts, faces, colors)         # whole or not at all

Marching cubes (Lorensen & Cline 1987), vectorised: each cell's 8 corners, inside where the value
is > level, make an 8-bit case; a 256-case table gives the case's triangles as triples of the
cell's 12 edges; a vertex sits on each crossed grid edge where the linear interpolation of the
two samples meets the level. A crossed edge has one global id (its axis and its first grid
point), so neighbouring cells share its vertex and a closed surface gives a watertight mesh.

The table is derived here, not typed in, from one rule: on each cell face the contour separates
the face's inside corners from its outside ones, and where that is ambiguous (inside corners
diagonally opposite) it cuts each inside corner off on its own. The rule sees only the face's
four corners, so the two cells beside a face draw the same segments on it; the segments, each
directed so the inside lies on one fixed hand, join into closed loops, and each loop becomes a
fan of triangles whose normals point from inside (dense) to outside. No fan diagonal lies on a
cell face, so every mesh edge on a face is a contour segment there: it is in exactly two
triangles, one in each cell, traversed in opposite directions. At most 5 triangles a case.

The grid is cut into slabs along x to bound the memory of the per-cell masks; each slab finds
its triangles' edge ids, and one sort of all of them numbers the vertices, so the mesh is
bit-identical whatever the slab size.

From a checkpoint: the fine network's density, sampled over the bounding box of the occupancy
grid's occupied cells (0 in the unoccupied ones, as the renderer has it; without a grid, the
scene box [-bound, bound]^3), plus one sample beyond each side, outside, so the mesh is closed.
The level is sigma = 50 by default, a stated default, not a measured optimum: a sample's alpha
is 1 - exp(-sigma * delta), and at the paper's Blender sampling (far - near = 4 over 64 + 128
samples, delta ~ 0.02) sigma = 50 makes a single sample ~65% opaque, so the surface lies about
where a ray would stop. Colours: what a camera outside the surface looking straight at a vertex
sees, along d = -n, n the vertex's outward normal (the mesh's area-weighted face normals): the
fine network volume-rendered on a short segment through the vertex (seen_colours).

Every scene kind: a Blender scene or a capture in its box is meshed where its grid is occupied,
in the world of its (normalised) cameras. A forward-facing capture's grid and network live in
NDC: the field is sampled there, from the near plane to the scene's farthest depth bound (NDC's
z' = 1 is infinitely far), and the vertices are mapped back to the world (from_ndc); its
density, and so the threshold, is per unit of NDC depth. A contracted capture is meshed within
the ball where the contraction is the identity (the object and the cameras; what lies beyond
is the background, held coarsely), in the world of its cameras.
"""

import argparse
import math
import os
import sys
import time

import numpy as np
import torch

import nerf_single as ns
import runtime
from data import DataError, scenes

# ----------------------------------------------------------------------------- the table
# corner c of a cell sits at offset (c & 1, c >> 1 & 1, c >> 2 & 1) along (x, y, z); edge e joins
# two corners that differ in one bit and runs along axis e // 4
CORNERS = [(c & 1, c >> 1 & 1, c >> 2 & 1) for c in range(8)]
EDGES = [(c, c | 1 << a) for a in range(3) for c in range(8) if not c >> a & 1]
MAX_TRIANGLES = 5


def _faces():
    """The cell's 6 faces: (axis, side, its 4 corners in cyclic order, the 4 edges between them)."""
    edge_of = {frozenset(e): i for i, e in enumerate(EDGES)}
    faces = []
    for a in range(3):
        b, c = (x for x in range(3) if x != a)
        for side in range(2):
            ring = [side << a | u << b | v << c for u, v in ((0, 0), (1, 0), (1, 1), (0, 1))]
            faces.append((a, side, ring, [edge_of[frozenset((ring[q], ring[(q + 1) % 4]))] for q in range(4)]))
    return faces


def _case_triangles(case, faces, edge_faces):
    """The triangles (edge triples) of one case: the face contours, joined into loops, each loop a fan."""
    mid = [np.add(CORNERS[p], CORNERS[q]) / 2 for p, q in EDGES]
    nxt = {}
    for a, side, ring, edge in faces:
        inside = [case >> c & 1 for c in ring]
        crossed = [q for q in range(4) if inside[q] != inside[(q + 1) % 4]]
        if len(crossed) == 2:
            pairs = [(edge[crossed[0]], edge[crossed[1]], ring[inside.index(1)])]
        else:  # 0 crossings, or 4: inside corners opposite, each cut off alone (edges q-1 and q meet at corner q)
            pairs = [(edge[q - 1], edge[q], ring[q]) for q in range(4) if inside[q] and len(crossed) == 4]
        for A, B, corner in pairs:
            # direct the segment A -> B so that, seen from outside the cell, the inside corner is on its
            # right: (B - A) x (corner - A) points into the cell; then the loops' fans face outward
            normal = np.zeros(3)
            normal[a] = 2 * side - 1
            if np.cross(mid[B] - mid[A], np.subtract(CORNERS[corner], mid[A])) @ normal > 0:
                A, B = B, A
            nxt[A] = B
    assert sorted(nxt) == sorted(nxt.values()), f"case {case}: the face contours do not close"
    triangles, left = [], set(nxt)
    while left:
        loop = [min(left)]
        while nxt[loop[-1]] != loop[0]:
            loop.append(nxt[loop[-1]])
        left -= set(loop)
        # the first fan whose diagonals run through the cell, none along a face: there it could be the
        # neighbour's diagonal too, and then its edge would be in four triangles
        k = len(loop)
        starts = [
            r for r in range(k) if all(not edge_faces[loop[r]] & edge_faces[loop[(r + i) % k]] for i in range(2, k - 1))
        ]
        assert starts, f"case {case}: no fan of loop {loop} keeps its diagonals off the faces"
        fan = loop[starts[0] :] + loop[: starts[0]]
        triangles += [(fan[0], fan[i], fan[i + 1]) for i in range(1, k - 1)]
    assert len(triangles) <= MAX_TRIANGLES
    return triangles


def _table():
    """[256, 5, 3] edges of each case's triangles (-1 beyond them) and [256] their number."""
    faces = _faces()
    edge_faces = [{f for f, face in enumerate(faces) if e in face[3]} for e in range(12)]
    table, count = torch.full((256, MAX_TRIANGLES, 3), -1, dtype=torch.long), torch.zeros(256, dtype=torch.long)
    for case in range(256):
        triangles = _case_triangles(case, faces, edge_faces)
        count[case] = len(triangles)
        if triangles:
            table[case, : len(triangles)] = torch.tensor(triangles)
    return table, count


TRIANGLES, N_TRIANGLES = _table()  # built once, at import, in ~0.1 s


# ----------------------------------------------------------------------------- marching cubes
SLAB_CELLS = 1 << 22  # cells per slab: a few bytes each of masks and case codes, tens of MiB a slab


def marching_cubes(values, level, lo, hi, slab=None):
    """The level set of values [X, Y, Z], sampled at lo + (hi - lo) * (i, j, k) / (shape - 1), as
    verts float32 [V, 3] (world units) and faces int64 [F, 3], on values' device; normals point
    from where values > level to where not. `slab` cell planes along x at a time (None: ~4M cells)."""
    if values.dim() != 3 or not values.is_floating_point():
        raise ValueError(f"values must be a float tensor [X, Y, Z], not {values.dtype} {tuple(values.shape)}")
    device, (X, Y, Z) = values.device, values.shape
    lo, hi = (torch.as_tensor(v, dtype=torch.float32).to(device) for v in (lo, hi))
    if min(X, Y, Z) < 2:
        return torch.zeros(0, 3, device=device), torch.zeros(0, 3, dtype=torch.long, device=device)
    values = values.contiguous()
    N, plane = X * Y * Z, (Y - 1) * (Z - 1)
    # edge e of the cell at grid point p has the id axis * N + (p + offset of its first corner)
    offset = [x * Y * Z + y * Z + z for x, y, z in CORNERS]
    edge_offset = torch.tensor([e // 4 * N + offset[p] for e, (p, _) in enumerate(EDGES)], device=device)
    table, count = TRIANGLES.to(device), N_TRIANGLES.to(device)
    slab = slab or max(1, SLAB_CELLS // plane)
    ids = []
    for x0 in range(0, X - 1, slab):
        n = min(slab, X - 1 - x0)
        inside = values[x0 : x0 + n + 1] > level
        case = torch.zeros(n, Y - 1, Z - 1, dtype=torch.uint8, device=device)
        for c, (dx, dy, dz) in enumerate(CORNERS):
            case.add_(inside[dx : dx + n, dy : dy + Y - 1, dz : dz + Z - 1].to(torch.uint8), alpha=1 << c)
        del inside
        case = case.view(-1)
        cell = ((case != 0) & (case != 255)).nonzero()[:, 0]  # in (i, j, k) order: the faces' order in any slabs
        case = case[cell].long()
        point = (cell // plane + x0) * (Y * Z) + cell // (Z - 1) % (Y - 1) * Z + cell % (Z - 1)
        keep = torch.arange(MAX_TRIANGLES, device=device) < count[case][:, None]
        ids.append((point[:, None, None] + edge_offset[table[case]])[keep])  # [F_slab, 3]
    edge, faces = torch.unique(torch.cat(ids), sorted=True, return_inverse=True)
    # the vertex on each crossed edge: where the line through its two samples meets the level
    axis, p = edge // N, edge % N
    flat = values.view(-1)
    v0, v1 = flat[p], flat[p + torch.tensor([Y * Z, Z, 1], device=device)[axis]]
    t = torch.nan_to_num((level - v0) / (v1 - v0), nan=0.5).clamp(0, 1).float()
    ijk = torch.stack([p // (Y * Z), p // Z % Y, p % Z], -1).float()
    ijk += torch.nn.functional.one_hot(axis, 3).float() * t[:, None]
    size = torch.tensor([X, Y, Z], dtype=torch.float32, device=device)
    return lo + ijk * ((hi - lo) / (size - 1)), faces.view(-1, 3)


def grid_values(fn, lo, hi, res, chunk=1 << 16, device=None):
    """fn(points [M, 3]) -> [M] at the res^3 (or res = (X, Y, Z)) grid points lo + (hi - lo) * ijk / (res - 1),
    as float32 [X, Y, Z]; fn sees at most `chunk` points at a time."""
    shape = (res,) * 3 if isinstance(res, int) else tuple(res)
    if min(shape) < 2:
        raise ValueError(f"a grid needs at least 2 samples a side, not {shape}")
    device = torch.device(device) if device is not None else getattr(lo, "device", torch.device("cpu"))
    lo, hi = (torch.as_tensor(v, dtype=torch.float32).to(device) for v in (lo, hi))
    step = (hi - lo) / (torch.tensor(shape, dtype=torch.float32, device=device) - 1)
    out = torch.empty(shape, dtype=torch.float32, device=device)
    flat, (_, Y, Z) = out.view(-1), shape
    for start in range(0, flat.numel(), chunk):
        i = torch.arange(start, min(start + chunk, flat.numel()), device=device)
        flat[start : start + len(i)] = fn(
            lo + torch.stack([i // (Y * Z), i // Z % Y, i % Z], -1).float() * step
        ).reshape(-1)
    return out


def vertex_normals(verts, faces):
    """Unit outward normals [V, 3]: the sum of the faces' area-weighted normals around each vertex."""
    v = verts[faces]
    face_normals = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    normals = torch.zeros_like(verts).index_add_(0, faces.reshape(-1), face_normals.repeat_interleave(3, 0))
    return torch.nn.functional.normalize(normals, dim=-1)


# ----------------------------------------------------------------------------- PLY
def write_ply(path, verts, faces, colors=None):
    """A binary little-endian PLY: float32 x y z (uchar red green blue when colors [V, 3] in [0, 1]
    are given) a vertex, a uchar-counted int32 list a face. Whole or not at all: written to a
    temporary beside path (still a .ply; its name holds the process id), synced, then renamed."""
    verts = verts.detach().cpu().float().numpy()
    faces = faces.detach().cpu().numpy()
    if len(verts) >= 2**31:
        raise ValueError(f"{len(verts)} vertices: more than PLY's int32 face indices can number")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(verts), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = verts.T
    if colors is not None:
        rgb = (colors.detach().float().nan_to_num(0).clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        vertex["red"], vertex["green"], vertex["blue"] = rgb.T
    face = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"], face["v"] = 3, faces
    header = ["ply", "format binary_little_endian 1.0", "comment mini-NeRF mesh.py", f"element vertex {len(verts)}"]
    header += [f"property {'float' if t == '<f4' else 'uchar'} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(vertex.tobytes())
            f.write(face.tobytes())

    runtime.write_atomic(str(path), write)


# ----------------------------------------------------------------------------- from a checkpoint
class MeshError(Exception):
    """Bad input from the user: one line on stderr, exit code 2."""


def memory_check(res, chunk, devices, width=256):
    """Refuse (MeshError) a grid that would need over half the memory left on every one of
    `devices` (half the free GPU memory on CUDA, else half of the host's MemAvailable, or of its
    RAM where that cannot be read, as on macOS, whose MPS shares it), before allocating:
    the float32 values, the slab's cell masks, the network's activations on a chunk, and an
    allowance for the mesh (16 res^2 triangles at ~100 B each: its size follows the surface)."""
    need = 4 * res**3 + 16 * min(SLAB_CELLS, res**3) + 4 * 8 * width * chunk + 100 * 16 * res**2
    limits = {}
    for device in devices:
        if device.type == "cuda":
            limits[str(device)] = torch.cuda.mem_get_info(device)[0] // 2
        else:
            try:
                with open("/proc/meminfo") as f:
                    avail = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
            except (OSError, StopIteration, ValueError):
                key = "SC_AVPHYS_PAGES" if "SC_AVPHYS_PAGES" in os.sysconf_names else "SC_PHYS_PAGES"
                avail = os.sysconf(key) * os.sysconf("SC_PAGE_SIZE")
            limits["host" if device.type == "cpu" else str(device)] = avail // 2
    if need > max(limits.values()):
        where = ", ".join(f"{v / 2**30:.1f} GiB on {k}" for k, v in limits.items())
        raise MeshError(
            f"--res {res} needs about {need / 2**30:.3g} GiB ({res}^3 float32 samples and more); "
            f"the limit is half the memory available: {where}: lower --res"
        )


def from_ndc(pts, scale, near=1.0):
    """World points of NDC points [..., 3] (nerf_single.ndc_rays' map inverted): z' = 1 + 2 near / z gives
    z = 2 near / (z' - 1), then x = -x' z / a_x and y = -y' z / a_y."""
    z = 2 * near / (pts[..., 2] - 1)
    return torch.stack([-pts[..., 0] * z / scale[0], -pts[..., 1] * z / scale[1], z], -1)


def checkpoint_mesh(r, res, threshold, chunk):
    """The restored run r's density level set at `threshold`: verts, faces, colours, and the
    (min, max) of the sampled field. The field is the fine network's sigma before ReLU (smooth,
    so the edges' interpolation is linear in what was learnt), 0 where no ray samples it."""
    fine, device, bound = r.model["fine"].eval(), r.device, r.cfg.bound
    if r.cfg.scene_space == "contract":  # the world within the ball, where contract is the identity
        fine = Contracted(fine, bound / 2)
    if r.grid is not None:
        n = r.grid.cells
        occ = r.grid.occupied.view(n, n, n).nonzero()
        if not len(occ):
            raise MeshError("the occupancy grid has no occupied cell: the scene is empty")
        cell = 2 * bound / n
        lo, hi = occ.min(0).values * cell - bound, (occ.max(0).values + 1) * cell - bound
        inside = r.grid.lookup if r.cfg.scene_space != "contract" else lambda p: r.grid.lookup(fine.contract(p))
    else:
        lo, hi = torch.full((3,), -bound, device=device), torch.full((3,), bound, device=device)
        inside = lambda p: (p.abs() <= bound).all(-1)
    if r.cfg.scene_space == "contract":  # the ball of radius bound / 2, whose cube the box is clamped to
        lo, hi = lo.clamp(-bound / 2, bound / 2), hi.clamp(-bound / 2, bound / 2)
        if not (lo < hi).all():
            raise MeshError(f"no occupied cell lies within radius {bound / 2:g}, the world as it is: nothing to mesh")
    if r.cfg.scene_space == "ndc":  # up to the scene's farthest depth bound: z' = 1 there would be infinitely far
        _, bounds = scenes.cameras(scenes.scene_folder(r.cfg), r.cfg.factor)
        hi[2] = min(hi[2].item(), 1.0 - 2.0 / float(bounds.max()))
        scale = scenes.load_views(r.cfg, "test", skip=sys.maxsize).camera.ndc
    step = (hi - lo) / (res - 3)  # res samples: res - 2 across the box, one more beyond each side, 0 there
    lo, hi = (lo - step).float(), (hi + step).float()

    def field(p):
        sigma, m = p.new_zeros(len(p)), inside(p)
        sigma[m] = fine.density(p[m]).float()
        return sigma

    with torch.no_grad():
        values = grid_values(field, lo, hi, res, chunk, device)
        seen = values.min().item(), values.max().item()
        pts, faces = marching_cubes(values, threshold, lo, hi)
        del values
        verts = pts
        if r.cfg.scene_space == "ndc":
            verts, faces = from_ndc(pts, scale), faces[:, [0, 2, 1]]  # NDC's map turns orientation inside out
        if not len(faces):
            return verts, faces, None, seen
        d = -vertex_normals(verts, faces)
        d[d.norm(dim=-1) == 0] = torch.tensor([0.0, 0.0, -1.0], device=device)  # a vertex of degenerate faces only
        rgb = seen_colours(fine, pts, -vertex_normals(pts, faces_in(r, faces)), d, step.max().item(), chunk)
    return verts, faces, rgb, seen


class Contracted(torch.nn.Module):
    """A contracted scene's network seen from the world: the points it is given are contracted first."""

    def __init__(self, net, radius):
        super().__init__()
        self.net, self.contract = net, lambda p: ns.contract(p, radius)

    def density(self, p):
        return self.net.density(self.contract(p))

    def forward(self, p, d):
        return self.net(self.contract(p), d)


def faces_in(r, faces):  # the faces as oriented in the scene's space (NDC's map reverses them)
    return faces[:, [0, 2, 1]] if r.cfg.scene_space == "ndc" else faces


def seen_colours(fine, pts, inward, d, step, chunk, n=16):
    """What a camera looking along world directions d [V, 3] sees at each vertex pts [V, 3] (scene space):
    the fine network volume-rendered (Eq. 3) on n samples from 2 grid steps outside the vertex to 2 inside
    along `inward` (the scene-space -n), over the opacity it reaches. A colour from the surface a ray stops
    at, not from the one point of the level set, where the density is still rising."""
    t = torch.linspace(0.0, 4 * step, n, device=pts.device)
    out = []
    for k in range(0, len(pts), chunk):
        p = pts[k : k + chunk, None] + (t[:, None] - 2 * step) * inward[k : k + chunk, None]
        raw = fine(p, d[k : k + chunk, None].expand(-1, n, -1)).float()
        z = t.expand(len(p), n)
        rgb, _, weights = ns.volume_render(raw, z, ns.intervals(z, inward[k : k + chunk], z[:, -1:]))
        out.append(rgb / weights.sum(-1, keepdim=True).clamp(min=1e-6))
    return torch.cat(out).clamp(0, 1)


def picture(verts, faces, colors, camera, c2w, light=(0.3, 0.5, 0.8)):
    """The mesh seen by `camera` (nerf_single's Camera of one view) from c2w, [H, W, 3] on white: each face a
    point at its centroid, the nearest per pixel (a z-buffer by scatter_reduce), its vertex colours' mean times
    0.4 + 0.6 |n . light|. Enough to see a dense mesh without a viewer; small faces leave no holes."""
    v = (verts.float() - c2w[:3, 3]) @ c2w[:3, :3]  # camera coordinates, looking down -z
    centre = v[faces].mean(1)
    depth = -centre[:, 2]
    fx, fy = camera.focal.tolist()
    cx, cy = camera.center.tolist()
    i = (centre[:, 0] / depth * fx + cx).floor().long()
    j = (-centre[:, 1] / depth * fy + cy).floor().long()
    keep = (depth > 0) & (i >= 0) & (i < camera.width) & (j >= 0) & (j < camera.height)
    pixel = (j * camera.width + i)[keep]
    nearest = torch.full((camera.height * camera.width,), math.inf).scatter_reduce(0, pixel, depth[keep], "amin")
    front = depth[keep] == nearest[pixel]
    n = torch.nn.functional.normalize(
        torch.linalg.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    )
    shade = 0.4 + 0.6 * (n @ torch.nn.functional.normalize(torch.tensor(light), dim=0)).abs()
    rgb = colors.float()[faces].mean(1) * shade[:, None]
    image = torch.ones(camera.height * camera.width, 3)
    image[pixel[front]] = rgb[keep][front]
    return image.reshape(camera.height, camera.width, 3)


def main(argv=None):
    """The command line: exit 0, 2 on bad input, 1 where the mesh cannot be written."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint", required=True, help="a checkpoint of nerf_single.py, e.g. checkpoints/builtin/latest.pt"
    )
    p.add_argument(
        "--res", type=int, default=256, help="samples a side over the occupied box (default 256, at least 8)"
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=50.0,
        help="the density sigma of the surface (a stated default, 50: a sample's alpha is 1 - exp(-sigma * delta), "
        "~0.65 at the paper's Blender spacing delta ~ 0.02, so rays stop about there)",
    )
    p.add_argument("--out", help="the PLY to write (default: mesh_<iter>.ply beside the checkpoint)")
    p.add_argument("--chunk", type=int, default=1 << 16, help="points per network call (default 65536)")
    p.add_argument("--picture", metavar="PNG", help="also a picture of the mesh from the scene's first video camera")
    args = p.parse_args(argv)
    try:
        if args.res < 8:
            raise MeshError(f"--res {args.res}: at least 8 samples a side")
        if not 0 < args.threshold < math.inf:
            raise MeshError(f"--threshold {args.threshold}: a density, > 0")
        if not 1 <= args.chunk <= 1 << 24:
            raise MeshError(f"--chunk {args.chunk}: from 1 to {1 << 24}")
        # before the checkpoint is read, against the most memory any device here has; after, against its own
        cuda = [torch.device("cuda", i) for i in range(torch.cuda.device_count())]
        memory_check(args.res, args.chunk, [torch.device("cpu"), *cuda])
        r = ns.restore(args.checkpoint)
        memory_check(args.res, args.chunk, [r.device], r.cfg.W)
        out = args.out or os.path.join(os.path.dirname(args.checkpoint), f"mesh_{r.iter}.ply")
        if not os.path.isdir(os.path.dirname(os.path.abspath(out))):
            raise MeshError(f"--out {out}: no such folder")
        t0 = time.perf_counter()
        verts, faces, colors, (low, high) = checkpoint_mesh(r, args.res, args.threshold, args.chunk)
        if not len(faces):
            raise MeshError(
                f"no surface at density {args.threshold:g}: the sampled density runs from {low:.4g} to {high:.4g}; "
                f"choose a --threshold within it"
            )
    except (runtime.UserError, DataError, MeshError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        write_ply(out, verts, faces, colors)
    except OSError as e:  # a full disk, a read-only folder: no half-written mesh is left
        print(f"error: cannot write {out}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"{len(verts)} vertices, {len(faces)} faces in {time.perf_counter() - t0:.1f} s: {out}")
    if args.picture:
        camera = ns.view_camera(scenes.load_views(r.cfg, "test", skip=sys.maxsize).camera, 0)
        path = scenes.video_path(r.cfg, 1)
        camera = camera._replace(height=2 * camera.height, width=2 * camera.width, focal=2 * camera.focal,
                                 center=2 * camera.center)  # fmt: skip
        ns.save_image(args.picture, picture(verts.cpu(), faces.cpu(), colors.cpu(), camera, path[0].float()))
        print(f"picture: {args.picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
