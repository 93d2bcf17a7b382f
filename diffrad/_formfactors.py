"""Stage 3: Monte-Carlo ray-traced form factors (Nusselt's analogue), traced by Mitsuba.

Each patch shoots ``rays`` rays from stratified points with cosine-weighted, stratified
directions. A cosine-weighted direction hits patch j with probability F_ij (the projected
solid angle of j over pi), so F_ij = (rays of i whose first hit is the front of j) / rays:
blocking is exact up to sampling. Points and directions are two Hammersley sets, each
Cranley-Patterson rotated per patch, paired by a per-patch Kensler permutation so that
position and direction strata are decorrelated. Everything is unbiased per ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ._errors import DiffradError
from ._patches import Patches
from ._progress import progress

DEFAULT_RAYS = 1024
CHUNK_RAYS = 1 << 22  # rays traced per kernel: bounds memory at O(chunk), not O(n * rays)


@dataclass(frozen=True, eq=False)
class FormFactors:
    """Sparse F in CSR form: row i lists the patches j that patch i's rays hit first."""

    n: int
    rays: int
    seed: int
    indptr: np.ndarray  # (n + 1,) int64
    indices: np.ndarray  # (nnz,) int32
    counts: np.ndarray  # (nnz,) int32 ray counts; F_ij = counts / rays

    @property
    def values(self) -> np.ndarray:
        return self.counts / self.rays

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @property
    def rows(self) -> np.ndarray:
        return np.repeat(np.arange(self.n), np.diff(self.indptr))

    def row_sums(self) -> np.ndarray:
        return np.add.reduceat(self.values, self.indptr[:-1]) * (np.diff(self.indptr) > 0)

    def to_dense(self) -> np.ndarray:
        """Dense n x n matrix (tests and the direct solver only)."""
        dense = np.zeros((self.n, self.n))
        dense[self.rows, self.indices] = self.values  # CSR entries are unique per (i, j)
        return dense

    def grouped(self, patches: Patches) -> np.ndarray:
        """Shape-level F_GH = (1/A_G) sum_{i in G} A_i sum_{j in H} F_ij."""
        shape = patches.shape
        g = len(patches.shape_ids)
        weight = patches.area[self.rows] * self.values
        key = shape[self.rows] * g + shape[self.indices]
        total = np.bincount(key, weights=weight, minlength=g * g).reshape(g, g)
        area = np.bincount(shape, weights=patches.area, minlength=g)
        return total / area[:, None]


def _frac(x):
    """x mod 1 in [0, 1); float32 rounding must not give exactly 1."""
    return dr.minimum(x - dr.floor(x), 0.99999994)


def _radical_inverse(index):
    return mi.radical_inverse_2(index, mi.UInt32(0))


def _trace_mesh(patches: Patches, origin: np.ndarray):
    """One Mitsuba mesh holding every triangle, so a hit's prim_index is the triangle id."""
    v = (patches.vertices - origin).astype(np.float32)
    mesh = mi.Mesh("diffrad_patches", len(v), len(patches.faces))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt32(patches.faces.astype(np.uint32).ravel())
    params.update()
    return mi.load_dict({"type": "scene", "patches": mesh})


class _Tracer:
    """Dr.Jit state for tracing rays from patches (built once per geometry)."""

    def __init__(self, patches: Patches):
        # Trace in a frame centred on the scene: float32 keeps its precision far from the origin.
        self.origin = 0.5 * (patches.vertices.min(axis=0) + patches.vertices.max(axis=0))
        self.scene = _trace_mesh(patches, self.origin)
        tri = patches.vertices[patches.faces] - self.origin
        corners = tri[patches.patch_tri]
        self.p0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
        self.e1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
        self.e2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
        self.normal = mi.Normal3f(*patches.normal.T.astype(np.float32))
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        tri_n = cross / np.linalg.norm(cross, axis=1)[:, None]
        self.tri_normal = mi.Vector3f(*tri_n.T.astype(np.float32))
        self.tri_front = mi.Int32(patches.tri_front.astype(np.int32))
        self.tri_back = mi.Int32(patches.tri_back.astype(np.int32))

    def rays(self, first: int, count: int, rays: int, seed: int):
        """Rays of patches [first, first + count): stratified points and cosine directions."""
        idx = dr.arange(mi.UInt32, count * rays)
        patch = mi.UInt32(first) + idx // rays
        k = idx % rays
        key = patch * 4
        r = [mi.sample_tea_float32(key + c, mi.UInt32(seed), 4) for c in range(4)]
        perm_seed = mi.sample_tea_32(patch, mi.UInt32(seed ^ 0x9E3779B9), 4)[0]
        inv = 1.0 / rays
        # Position: rotated Hammersley point, warped onto the triangle (uniform in area).
        x1 = _frac((mi.Float(k) + 0.5) * inv + r[0])
        y1 = _frac(_radical_inverse(k) + r[1])
        t = dr.sqrt(1.0 - x1)
        b1, b2 = 1.0 - t, t * y1
        p0 = dr.gather(mi.Point3f, self.p0, patch)
        e1 = dr.gather(mi.Vector3f, self.e1, patch)
        e2 = dr.gather(mi.Vector3f, self.e2, patch)
        n = dr.gather(mi.Normal3f, self.normal, patch)
        # Direction: a second rotated Hammersley set, paired by a per-patch permutation.
        k2 = mi.permute_kensler(k, rays, perm_seed)
        x2 = _frac((mi.Float(k2) + 0.5) * inv + r[2])
        y2 = _frac(_radical_inverse(k2) + r[3])
        local = mi.warp.square_to_cosine_hemisphere(mi.Point2f(x2, y2))
        d = mi.Frame3f(n).to_world(local)
        si = dr.zeros(mi.SurfaceInteraction3f, count * rays)
        si.p = p0 + b1 * e1 + b2 * e2
        si.n = n
        return si.spawn_ray(d)

    def first_hit(self, ray) -> mi.Int32:
        """Patch whose front the ray hits first; -1 for a miss or the back of a one-sided shape."""
        hit = self.scene.ray_intersect_preliminary(ray, coherent=False)
        tri = dr.select(hit.is_valid(), hit.prim_index, 0)
        front = dr.dot(ray.d, dr.gather(mi.Vector3f, self.tri_normal, tri)) < 0
        j = dr.select(
            front, dr.gather(mi.Int32, self.tri_front, tri), dr.gather(mi.Int32, self.tri_back, tri)
        )
        return dr.select(hit.is_valid(), j, -1)


def _csr_rows(hits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run-length encode sorted rows of hit patch ids: (row, col, count) of each non-zero."""
    rows, rays = hits.shape
    s = np.sort(hits, axis=1).ravel()
    row = np.repeat(np.arange(rows), rays)
    start = np.ones(len(s), dtype=bool)
    start[1:] = (s[1:] != s[:-1]) | (row[1:] != row[:-1])
    pos = np.flatnonzero(start)
    counts = np.diff(np.append(pos, len(s)))
    keep = s[pos] >= 0
    return row[pos][keep], s[pos][keep], counts[keep]


def compute_form_factors(
    patches: Patches, *, rays: int = DEFAULT_RAYS, seed: int = 0, show_progress: bool = True
) -> FormFactors:
    """Trace ``rays`` rays per patch and return the sparse form-factor matrix."""
    if not (isinstance(rays, int) and rays > 0):
        raise DiffradError(f"--rays {rays}: must be a positive integer")
    if not (0 <= seed < 2**32):
        raise DiffradError(f"--seed {seed}: must be in [0, 2^32)")
    tracer = _Tracer(patches)
    n = patches.n
    per_chunk = max(1, CHUNK_RAYS // rays)
    rows, cols, counts = [], [], []
    starts = range(0, n, per_chunk)
    for first in progress(starts, desc="form factors", unit="chunk", disable=not show_progress):
        count = min(per_chunk, n - first)
        # Generation and tracing fuse into one kernel; only the hit ids reach the host.
        hit = tracer.first_hit(tracer.rays(first, count, rays, seed))
        r, c, k = _csr_rows(np.array(hit, dtype=np.int32).reshape(count, rays))
        rows.append(r + first)
        cols.append(c)
        counts.append(k)
    rows = np.concatenate(rows)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return FormFactors(
        n=n,
        rays=rays,
        seed=seed,
        indptr=indptr,
        indices=np.concatenate(cols).astype(np.int32),
        counts=np.concatenate(counts).astype(np.int32),
    )
