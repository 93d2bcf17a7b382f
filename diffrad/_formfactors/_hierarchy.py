"""Hierarchical radiosity with clustering: method ``hierarchical``.

Hanrahan, Salzman and Aupperle (1991) link elements of a hierarchy at the coarsest level at
which the energy they exchange is small; Smits, Arvo and Greenberg (1994) and Sillion (1995)
extend the hierarchy above the input patches to clusters of patches, so that the links grow
as O(n) and not as O(n^2) or O(n * rays).

**Hierarchy.** Patches are sorted by (shape, side, Morton code of the centroid) and paired up
level by level: node k of level l holds the sorted patches [k 2^l, (k + 1) 2^l), so the tree
is implicit (parent k // 2) and each level is one array. Level 0 is the patches themselves,
the top level one cluster of the whole scene. Sorting by shape and side first keeps the
lower clusters on one surface, facing one way.

**Links** are refined top-down, one level of the candidate list at a time (vectorised, not a
loop over links), from all pairs of the first level with at most ``START_NODES`` nodes. For a
candidate (receiver p, sender q) at centre distance d, with bounding-sphere radii r_p, r_q,
the oracle bounds the error in p's radiosity that accepting it may make (the "B F" oracle of
HSA91, split by its two causes), relative to the scene's mean radiosity:

* at the receiver, rho_p F^ B_q^max g_p: the gathered light is pushed to all of p's patches
  alike, though it varies across p by a fraction g_p = min(1, ``SPREAD`` r_p / d) (1 for a
  receiver whose normals spread past ``CONE``);
* at the sender, rho_p F^ (B_q^max - B_q^min) g_q: the pull takes q's area mean of B, though
  p sees its parts with weights that vary by g_q = min(1, ``SPREAD`` r_q / d) (1 for a sender
  whose normals spread),

with F^ = min(1, A_q / (pi (d - r_p - r_q)^2)) the unoccluded bound on F_pq. The node whose
term exceeds ``tol`` (the larger, if both) is split; nodes nearer than ``NEAR`` (r_p + r_q)
are split in any case (the larger in area), down to patch pairs; a self-link (p, p) splits
into the four pairs of its children. Pairs that exchange no light (a planar node and the
other wholly behind its plane, or two nodes in one plane) are dropped. Patches are never
split: the mesh sets the finest level (``_patches``, ``--max-edge``, ``--patches``).

The radiosity range of the first pass is the source S up to S plus the ambient term of Cohen
et al. (1988), rho^/(1 - rho^) <S>_A; each further pass (``passes``) refines anew from the
range of the previous pass's solution (a host Jacobi solve to 1e-3).

**Form factors.** A far link (not near) is estimated from ``samples`` point pairs, x on p and
y on q, area-uniform over their patches' triangles (stratified over the triangles, so each
patch of a cluster is sampled in proportion to its area), one shadow ray each:

    F_pq ~ 1/S sum_s A_q cos(t_x) cos(t_y) V(x, y) / (pi r^2);

it is unbiased, and bounded because far nodes are at least (NEAR - 1)(r_p + r_q) apart. A
near pair of patches is estimated by ``rays`` cosine-weighted hemisphere rays per patch, the
rays of ``_raytrace`` (blocking exact, no 1/r^2 at a common edge or between touching faces):
F_ij is the fraction of i's rays whose first hit is the front of j.

**The solve on the links** (``_solvers._hierarchical``): pull (a node's radiosity is the area
mean of its patches'), gather along links, push (a patch receives what every node above it
gathered), so that K = Push L Pull replaces F in every Dr.Jit solve and in the adjoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError, OptionError
from .._core._progress import progress
from .._patches._mesh import Patches
from ._analytic import shadow_rays_between
from ._raytrace import _csr_rows
from ._tracing import Tracer, nudge_inward

DEFAULT_TOL = 3e-3  # error a link may carry, relative to the mean radiosity
DEFAULT_SAMPLES = 16  # point pairs per link between nodes that are not near
DEFAULT_RAYS = 512  # hemisphere rays per patch for the links between near patches
NEAR = 1.5  # nodes closer than NEAR (r_p + r_q) are always split
SPREAD = 2.0  # the oracle's variation across a node: SPREAD r / d
CONE = 0.95  # a node whose normals deviate by more than acos(CONE) from their mean spreads
START_NODES = 64  # refinement starts from all pairs of the first level with at most this many
CHUNK = 1 << 21  # shadow rays per Dr.Jit kernel: memory O(chunk)
CANDIDATES = 1 << 21  # candidate links assessed at once
CHUNK_HEMISPHERE = 1 << 22  # hemisphere rays per kernel
MAX_ROUNDS = 200
DEFAULT_PASSES = 2  # refinements: the first by an estimate of B, the next by its solution
ROUGH_ITERATIONS = 200  # Jacobi sweeps of the solve between passes, at most
ROUGH_FACTOR = 4.0  # passes before the last refine to this multiple of the tolerance ...
ROUGH_FACTOR_SAMPLES = 4  # ... with this fraction of the samples and rays


@dataclass(frozen=True, eq=False)
class LinkedFormFactors:
    """Links between the nodes of an implicit binary hierarchy over the patches.

    Node ids: level 0 is the patches (ids 0..n-1, in patch order); level l >= 1 holds
    ``sizes[l]`` nodes at ids ``offsets[l] + k``. ``parent`` (n,) is the level-1 parent of
    each patch; above, the parent of node k is k // 2."""

    n: int
    parent: np.ndarray  # (n,) int64 level-1 node of each patch (its sorted position // 2)
    sizes: tuple[int, ...]  # nodes per level, sizes[0] == n
    node_area: np.ndarray  # (N,) float64, N = sum(sizes)
    recv: np.ndarray  # (m,) int32 node ids
    send: np.ndarray  # (m,) int32
    values: np.ndarray  # (m,) float32 F_pq, grey
    method: str = "hierarchical"
    options: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)  # refinement statistics (report)

    channels = 1

    @property
    def rays(self):
        return None  # no per-patch rays (progressive refinement cannot retrace them)

    @property
    def seed(self):
        return self.options.get("seed")

    @property
    def nnz(self) -> int:
        return len(self.values)

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)

    def parents(self, level: int) -> np.ndarray:
        """(sizes[level],) the index within level + 1 of each node's parent."""
        return self.parent if level == 0 else np.arange(self.sizes[level]) // 2

    # -- K = Push L Pull on the host, float64 (residuals, reports, tests) ---------------

    def _levels(self, values: np.ndarray) -> list[np.ndarray]:
        off = self.offsets
        return [values[off[k] : off[k] + s] for k, s in enumerate(self.sizes)]

    def pull(self, x: np.ndarray) -> np.ndarray:
        """(N, c) every node's area-weighted mean of (n, c) patch values x."""
        area = self._levels(self.node_area)
        out = [np.asarray(x, dtype=np.float64)]
        for lv in range(1, len(self.sizes)):
            up = self.parents(lv - 1)
            w = (area[lv - 1][:, None] * out[-1]) / area[lv][up][:, None]
            sums = [np.bincount(up, w[:, c], self.sizes[lv]) for c in range(w.shape[1])]
            out.append(np.stack(sums, 1))
        return np.concatenate(out)

    def push(self, y: np.ndarray) -> np.ndarray:
        """(n, c): each patch's sum of (N, c) node values over itself and its ancestors."""
        levels = self._levels(y)
        acc = levels[-1]
        for lv in range(len(self.sizes) - 2, -1, -1):
            acc = levels[lv] + acc[self.parents(lv)]
        return acc

    def links(self, v: np.ndarray, transpose: bool = False) -> np.ndarray:
        """(N, c) sum over links of F_pq v_q into p (or F_pq v_p into q, ``transpose``)."""
        to, frm = (self.send, self.recv) if transpose else (self.recv, self.send)
        total = sum(self.sizes)
        return np.stack(
            [np.bincount(to, self.values * v[frm, c], total) for c in range(v.shape[1])], 1
        )

    def dot(self, x: np.ndarray) -> np.ndarray:
        """K x (n, c): the gathered radiosity per patch, F x's counterpart."""
        return self.push(self.links(self.pull(x)))

    def row_sums(self) -> np.ndarray:
        """(n,) K 1: the fraction of each patch's hemisphere that reaches patches."""
        return self.dot(np.ones((self.n, 1)))[:, 0]

    def grouped(self, patches: Patches) -> np.ndarray:
        """Shape-level F_GH = (1/A_G) sum_{i in G} A_i (K 1_H)_i."""
        shape = patches.shape
        g = len(patches.shape_ids)
        onehot = np.zeros((self.n, g))
        onehot[np.arange(self.n), shape] = 1.0
        k = self.dot(onehot)  # (n, g)
        total = np.stack([np.bincount(shape, patches.area * k[:, h], g) for h in range(g)], 1)
        area = np.bincount(shape, weights=patches.area, minlength=g)
        return total / area[:, None]


# -------------------------------------------------------------------------------------------
# The hierarchy


def _morton(points: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of points (k, 3) in their bounding box (10 bits per axis)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-30) * 1023).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return code


@dataclass
class _Nodes:
    """Per-node statistics of every level, concatenated (node ids as in LinkedFormFactors)."""

    area: np.ndarray  # (N,)
    centre: np.ndarray  # (N, 3) bounding-box centre
    radius: np.ndarray  # (N,) half diagonal of the bounding box
    normal: np.ndarray  # (N, 3) unit area-weighted mean normal (0 if they cancel)
    cone: np.ndarray  # (N,) min over the node's patches of n_i . normal
    planar: np.ndarray  # (N,) bool: all patches in one plane facing one way
    offset: np.ndarray  # (N,) normal . x of that plane
    rho: np.ndarray  # (N,) largest reflectance (any channel)
    first: np.ndarray  # (N,) first sorted position
    count: np.ndarray  # (N,) patches in the node
    level: np.ndarray  # (N,)


def _patch_extent(patches: Patches):
    """Per patch, over all its triangles (a merged patch has several): the bounding box
    (lo, hi), the least cosine between a triangle's normal and the patch's, and whether
    they all lie in the patch's plane."""
    patch, tri = patches.members()  # grouped by patch
    corners = patches.vertices[patches.faces[tri]]  # (m, 3, 3)
    start = np.flatnonzero(np.r_[True, patch[1:] != patch[:-1]])
    lo = np.minimum.reduceat(corners.min(axis=1), start, axis=0)
    hi = np.maximum.reduceat(corners.max(axis=1), start, axis=0)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    unit = cross / np.linalg.norm(cross, axis=1)[:, None] * patches.patch_side[patch][:, None]
    normal = patches.normal[patch]
    cone = np.minimum.reduceat(np.einsum("ij,ij->i", unit, normal), start)
    offset = np.einsum("ij,ij->i", normal, patches.centroid[patch])
    height = np.abs(np.einsum("ij,ikj->ik", normal, corners) - offset[:, None]).max(axis=1)
    off = np.einsum("ij,ij->i", patches.normal, patches.centroid)
    flat = (cone > 1.0 - 1e-9) & (np.maximum.reduceat(height, start) <= 1e-6 * (1.0 + np.abs(off)))
    return lo, hi, cone, flat


def _hierarchy(patches: Patches):
    """(order, inverse order, sizes, _Nodes): the sorted patch order and each patch's place
    in it, the nodes per level, and their statistics."""
    n = patches.n
    centroid = patches.centroid
    code = _morton(centroid)
    order = np.lexsort((code, patches.patch_side, patches.shape))
    sizes = [n]
    while sizes[-1] > 1:
        sizes.append((sizes[-1] + 1) // 2)
    lo_leaf, hi_leaf, member_cone, member_flat = (x[order] for x in _patch_extent(patches))
    nrm = patches.normal[order]
    area = patches.area[order]
    plane = np.einsum("ij,ij->i", nrm, centroid[order])
    rho = patches.reflectance.max(axis=1)[order]
    stats = {k: [] for k in ("area", "centre", "radius", "normal", "cone", "planar", "offset",
                             "rho", "first", "count", "level")}  # fmt: skip
    for lv, size in enumerate(sizes):
        first = np.arange(size) << lv
        count = np.minimum(first + (1 << lv), n) - first
        red = lambda f, a, first=first: f.reduceat(a, first, axis=0)  # noqa: E731 (per node)
        a = red(np.add, area)
        lo, hi = red(np.minimum, lo_leaf), red(np.maximum, hi_leaf)
        s = red(np.add, nrm * area[:, None])
        length = np.linalg.norm(s, axis=1)
        mean = s / np.maximum(length, 1e-300)[:, None]
        owner = np.repeat(np.arange(size), count)
        cone = np.minimum.reduceat(np.einsum("ij,ij->i", nrm, mean[owner]), first)
        # A merged patch's triangles spread about its normal too (angles add up to at most
        # the two together; the smaller cosine is the oracle's estimate).
        cone = np.minimum(cone, red(np.minimum, member_cone))
        cone = np.where(length > 1e-12 * a, cone, -1.0)
        off = red(np.add, plane * area) / a
        spread = red(np.maximum, np.abs(plane - off[owner]))
        planar = (cone > 1.0 - 1e-9) & (spread <= 1e-6 * (1.0 + np.abs(off)))
        planar &= red(np.minimum, member_flat).astype(bool)
        for key, value in (("area", a), ("centre", 0.5 * (lo + hi)),
                           ("radius", 0.5 * np.linalg.norm(hi - lo, axis=1)), ("normal", mean),
                           ("cone", cone), ("planar", planar), ("offset", off),
                           ("rho", red(np.maximum, rho)),
                           ("first", first), ("count", count),
                           ("level", np.full(size, lv))):  # fmt: skip
            stats[key].append(value)
    nodes = _Nodes(**{k: np.concatenate(v) for k, v in stats.items()})
    # Level 0 in patch order (node id = patch id), as LinkedFormFactors numbers them.
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.arange(n)
    for name in ("area", "centre", "radius", "normal", "cone", "planar", "offset", "rho",
                 "first", "count"):  # fmt: skip
        arr = getattr(nodes, name)
        arr[:n] = arr[:n][inverse]
    return order, inverse, tuple(sizes), nodes


# -------------------------------------------------------------------------------------------
# Link refinement


def _children(ids: np.ndarray, nodes: _Nodes, offsets: np.ndarray, order: np.ndarray, sizes):
    """(first child, second child or -1) node ids of nodes ``ids`` (level >= 1)."""
    lv = nodes.level[ids]
    k = ids - offsets[lv]
    c0, c1 = 2 * k, 2 * k + 1
    sizes = np.asarray(sizes)
    has1 = c1 < sizes[lv - 1]
    leaf = lv == 1  # children are patches: sorted position -> patch id
    a = np.where(leaf, order[np.minimum(c0, len(order) - 1)], offsets[lv - 1] + c0)
    b = np.where(leaf, order[np.minimum(c1, len(order) - 1)], offsets[lv - 1] + c1)
    return a, np.where(has1, b, -1)


class _Elements:
    """The patches' triangles in the hierarchy's order (a node's triangles are contiguous),
    in Dr.Jit, for sampling points on nodes: area-uniform over a node's triangles."""

    def __init__(self, patches: Patches, order_inv: np.ndarray, origin: np.ndarray):
        patch, tri = patches.members()
        elem = np.lexsort((tri, order_inv[patch]))  # by the patch's sorted position
        patch, tri = patch[elem], tri[elem]
        corners = patches.vertices[patches.faces[tri]] - origin  # (m, 3, 3) tracer frame
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normal = cross / np.linalg.norm(cross, axis=1)[:, None] * patches.patch_side[patch][:, None]
        self.cum = np.cumsum(0.5 * np.linalg.norm(cross, axis=1))
        self.cum_jit = mi.Float64(self.cum)
        # First element of each sorted position (patch), and one past the last.
        counts = np.bincount(order_inv[patch], minlength=patches.n)
        self.start = np.concatenate([[0], np.cumsum(counts)])
        self.p0 = mi.Point3d(*corners[:, 0].T)
        self.e1 = mi.Vector3d(*(corners[:, 1] - corners[:, 0]).T)
        self.e2 = mi.Vector3d(*(corners[:, 2] - corners[:, 0]).T)
        self.normal = mi.Vector3d(*normal.T)

    def point(self, first, last, lo, hi, u0, u1, u2):
        """Area-uniform points on the elements [first, last] (per lane, Dr.Jit UInt32) whose
        cumulative areas run from ``lo`` to ``hi``, and the normals there: ``u0`` picks the
        element by area, ``u1, u2`` the point on it."""
        cum = self.cum_jit
        t = lo + mi.Float64(u0) * (hi - lo)
        elem = dr.binary_search(0, len(self.cum) - 1, lambda i: dr.gather(mi.Float64, cum, i) <= t)
        elem = dr.clip(elem, first, last)
        r = dr.sqrt(1.0 - mi.Float64(u1))
        b1, b2 = 1.0 - r, r * mi.Float64(u2)
        p0 = dr.gather(mi.Point3d, self.p0, elem)
        e1, e2 = dr.gather(mi.Vector3d, self.e1, elem), dr.gather(mi.Vector3d, self.e2, elem)
        p = p0 + b1 * e1 + b2 * e2
        # Moved inwards by the shadow ray's own offset (``shadow_rays_between``).
        step = (1.0 + dr.max(dr.abs(p))) * float(mi.math.RayEpsilon)
        return nudge_inward(p, p0, e1, e2, step), dr.gather(mi.Vector3d, self.normal, elem)

    def ranges(self, nodes, ids: np.ndarray):
        """(first, last, lo, hi) element ranges and their cumulative areas of nodes ``ids``."""
        first = self.start[nodes.first[ids]]
        last = self.start[nodes.first[ids] + nodes.count[ids]] - 1
        lo = np.where(first > 0, self.cum[np.maximum(first - 1, 0)], 0.0)
        return first, last, lo, self.cum[last]


def _estimate(tracer, elements, nodes, recv, send, samples: int, seed: int):
    """F_pq (m,) of links (recv, send), each from ``samples`` point pairs, in one Dr.Jit
    kernel per chunk: the element at each end stratified (which patch of a cluster, where on
    a patch), the sender's strata in a hashed order per link, positions within uniform."""
    m = len(recv)
    out = np.zeros(m)
    per_chunk = max(1, CHUNK // samples)
    for a in range(0, m, per_chunk):
        r, s = recv[a : a + per_chunk], send[a : a + per_chunk]
        count = len(r)
        idx = dr.arange(mi.UInt32, count * samples)
        link = idx // samples
        k = idx % samples
        key = (link + dr.opaque(mi.UInt32, a)) * 8
        seed_v = dr.opaque(mi.UInt32, seed)
        u = [mi.sample_tea_float32(key + c, seed_v, 4) for c in range(6)]
        perm = mi.permute_kensler(k, samples, mi.sample_tea_32(key, seed_v ^ 0x9E3779B9, 4)[0])
        inv = 1.0 / samples
        ends = []
        for ids, stratum, jitter, u1, u2 in ((r, k, u[0], u[1], u[2]), (s, perm, u[3], u[4], u[5])):
            first, last, lo, hi = elements.ranges(nodes, ids)
            g = lambda arr, t, link=link: dr.gather(t, t(arr), link)  # noqa: E731 (per lane)
            u0 = dr.minimum((mi.Float(stratum) + jitter) * inv, 0.99999994)
            ends.append(
                elements.point(
                    g(first.astype(np.uint32), mi.UInt32),
                    g(last.astype(np.uint32), mi.UInt32),
                    g(lo, mi.Float64),
                    g(hi, mi.Float64),
                    u0,
                    u1,
                    u2,
                )  # fmt: skip
            )
        (x, nx), (y, ny) = ends
        d = y - x
        r2 = dr.squared_norm(d)
        inv_r = dr.rsqrt(dr.maximum(r2, 1e-300))
        cx, cy = dr.dot(d, nx) * inv_r, -dr.dot(d, ny) * inv_r
        facing = (cx > 0) & (cy > 0)
        blocked = tracer.scene.ray_test(shadow_rays_between(x, nx, y, ny), facing)
        aq = dr.gather(mi.Float64, mi.Float64(nodes.area[s]), link)
        kernel = dr.select(facing & ~blocked, aq * cx * cy / (dr.pi * r2), 0.0)
        out[a : a + count] = np.array(dr.block_sum(kernel, samples), dtype=np.float64)
    return out / samples


def _near_form_factors(tracer, n, recv, send, rays, seed, show_progress) -> np.ndarray:
    """F_ij (m,) of near patch pairs (recv, send) from ``rays`` cosine-weighted rays per
    patch (``_raytrace``'s rays: blocking exact, no 1/r^2 at a common edge or between
    touching surfaces): the fraction of i's rays whose first hit is the front of j."""
    key = recv * n + send
    order = np.argsort(key)
    keys = key[order]
    counts = np.zeros(len(keys))
    senders = np.unique(recv)
    per_chunk = max(1, CHUNK_HEMISPHERE // rays)
    # Rays from the patches that have near links: chunks of consecutive ids between the
    # first and the last of them (one kernel each; patches in between without near links
    # only add rays, which find no key).
    lo, hi = (int(senders[0]), int(senders[-1]) + 1) if len(senders) else (0, 0)
    starts = range(lo, hi, per_chunk)
    for first in progress(starts, desc="near links", unit="chunk", disable=not show_progress):
        count = min(per_chunk, hi - first)
        hit = np.array(tracer.first_hit(tracer.rays(first, count, rays, seed)), dtype=np.int32)
        # Hits counted per (patch, patch) as the raytrace method does, then matched to keys.
        row, col, hits = _csr_rows(hit.reshape(count, rays))
        k = (row + first) * n + col
        pos = np.minimum(np.searchsorted(keys, k), max(len(keys) - 1, 0))
        match = keys[pos] == k if len(keys) else np.zeros(len(k), dtype=bool)
        counts += np.bincount(pos[match], hits[match], minlength=len(keys))
    out = np.empty(len(keys))
    out[order] = counts / rays
    return out


def hierarchical(
    patches: Patches,
    *,
    tol: float = DEFAULT_TOL,
    samples: int = DEFAULT_SAMPLES,
    rays: int = DEFAULT_RAYS,
    passes: int = DEFAULT_PASSES,
    seed: int = 0,
    show_progress: bool = True,
) -> LinkedFormFactors:
    """Links of a hierarchy over the patches and their form factors (module docstring)."""
    if not (isinstance(tol, float | int) and not isinstance(tol, bool) and 0 < tol < 1):
        raise OptionError("link_tol", "must be a number in (0, 1)", tol)
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples > 0):
        raise OptionError("samples", "must be a positive integer", samples)
    if not (isinstance(rays, int) and not isinstance(rays, bool) and rays > 0):
        raise OptionError("rays", "must be a positive integer", rays)
    if not (isinstance(passes, int) and not isinstance(passes, bool) and passes > 0):
        raise DiffradError(f"passes {passes}: must be a positive integer")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise OptionError("seed", "must be an integer in [0, 2^32)", seed)
    source = patches.source
    # First radiosity estimate of the oracle: the source plus Cohen et al.'s ambient term,
    # with the reflected part taken to vary across a node by up to that ambient term.
    area = patches.area
    rho_mean = np.clip((area[:, None] * patches.reflectance).sum(0) / area.sum(), 0, 0.999)
    ambient = (rho_mean / (1 - rho_mean) * (area[:, None] * source).sum(0) / area.sum()).max()
    b_max = source.max(axis=1) + ambient
    b_min = np.where(patches.reflectance.max(axis=1) > 0, source.min(axis=1), b_max)
    order, order_inv, sizes, nodes = _hierarchy(patches)
    tracer = Tracer(patches)
    elements = _Elements(patches, order_inv, tracer.origin)
    rng = np.random.default_rng(seed)
    for k in range(passes):
        # Every pass but the last ends in a rough solve whose B drives the next oracle; it
        # needs no more than a rough B, so it refines to a coarser tolerance.
        last = k + 1 == passes
        ff = _refine(patches, order, order_inv, sizes, nodes, tracer, elements, rng,
                     tol if last else ROUGH_FACTOR * tol,
                     samples if last else max(1, samples // ROUGH_FACTOR_SAMPLES),
                     rays if last else max(32, rays // ROUGH_FACTOR_SAMPLES),
                     b_max, b_min, show_progress)  # fmt: skip
        if k + 1 < passes:
            b = _rough_solve(ff, patches)
            b_max, b_min = b.max(axis=1), b.min(axis=1)
    ff.options.update(passes=passes, seed=seed)
    return ff


def _rough_solve(ff: LinkedFormFactors, patches: Patches) -> np.ndarray:
    """B to 1e-3 (Jacobi on the host): enough for the oracle of the next pass."""
    b = patches.source.copy()
    for _ in range(ROUGH_ITERATIONS):
        new = patches.source + patches.reflectance * ff.dot(b)
        change = np.abs(new - b).max() / max(np.abs(new).max(), 1e-300)
        b = new
        if change < 1e-3:
            break
    return b


def _node_range(values: np.ndarray, order: np.ndarray, nodes: _Nodes, fn) -> np.ndarray:
    """(N,) ``fn`` (np.maximum or np.minimum) of per-patch values over each node."""
    v = values[order]
    out = np.empty(len(nodes.level))
    lv0 = nodes.level == 0
    out[lv0] = values
    for lv in range(1, int(nodes.level.max()) + 1):
        sel = nodes.level == lv
        out[sel] = fn.reduceat(v, nodes.first[sel])
    return out


def _refine(patches, order, order_inv, sizes, nodes, tracer, elements, rng, tol, samples,
            rays, b_max, b_min, show_progress) -> LinkedFormFactors:  # fmt: skip
    """One refinement of the links from the coarsest level, for the radiosity range
    [b_min, b_max] of each patch (module docstring)."""
    n = patches.n
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    node_max = _node_range(b_max, order, nodes, np.maximum)
    node_spread = node_max - _node_range(b_min, order, nodes, np.minimum)
    b_ref = float((patches.area * b_max).sum() / patches.area.sum())
    if not b_ref > 0:  # no light: refine by geometry alone, as if B were anywhere in [0, 1]
        node_max, node_spread, b_ref = np.ones_like(node_max), np.ones_like(node_max), 1.0
    start = next(lv for lv, s in enumerate(sizes) if s <= START_NODES)
    ids = np.arange(sizes[start]) + offsets[start] if start > 0 else np.arange(n)
    recv, send = (a.ravel() for a in np.meshgrid(ids, ids, indexing="ij"))
    links_r, links_s, links_v = [], [], []
    near_r, near_s = [], []
    rounds = 0
    bar = progress(None, desc="links", unit="round", disable=not show_progress)
    while len(recv) and rounds < MAX_ROUNDS:
        rounds += 1
        bar.update(1)
        children_r, children_s = [], []
        # Candidates in chunks: memory O(CANDIDATES), whatever a level holds.
        for a in range(0, len(recv), CANDIDATES):
            r, s = recv[a : a + CANDIDATES], send[a : a + CANDIDATES]
            keep = ~((r == s) & (nodes.level[r] == 0))  # a patch sees none of itself
            keep &= ~_facing_away(nodes, r, s)
            r, s = r[keep], s[keep]
            split, split_p, near = _oracle(nodes, r, s, node_max, node_spread, b_ref, tol)
            done = ~split
            close = done & near
            near_r.append(r[close])
            near_s.append(s[close])
            far = done & ~near
            if far.any():
                fr, fs = r[far], s[far]
                v = _estimate(tracer, elements, nodes, fr, fs, samples, int(rng.integers(2**32)))
                nz = v > 0
                links_r.append(fr[nz].astype(np.int32))
                links_s.append(fs[nz].astype(np.int32))
                links_v.append(v[nz].astype(np.float32))
            cr, cs = _split(r[split], s[split], split_p[split], nodes, offsets, order, sizes)
            children_r.append(cr)
            children_s.append(cs)
        bar.set_postfix_str(
            f"{sum(map(len, links_r))} links, {len(recv)} candidates", refresh=False
        )
        recv, send = np.concatenate(children_r), np.concatenate(children_s)
    bar.close()
    r, s = np.concatenate(near_r), np.concatenate(near_s)
    v = _near_form_factors(tracer, n, r, s, rays, int(rng.integers(2**32)), show_progress)
    nz = v > 0
    links_r.append(r[nz].astype(np.int32))
    links_s.append(s[nz].astype(np.int32))
    links_v.append(v[nz].astype(np.float32))
    patch_links = int(nz.sum())
    if len(recv):
        raise DiffradError(
            f"hierarchical form factors: link refinement did not end in {MAX_ROUNDS} rounds"
        )
    recv, send, values = (
        np.concatenate(x) if x else np.zeros(0) for x in (links_r, links_s, links_v)
    )
    info = {
        "links": int(len(values)),
        "rounds": rounds,
        "levels": len(sizes),
        "links_per_patch": float(len(values) / max(n, 1)),
        "patch_links": patch_links,
        "cluster_links": int(len(values) - patch_links),
    }
    return LinkedFormFactors(
        n=n,
        parent=(order_inv // 2).astype(np.int64),
        sizes=sizes,
        node_area=nodes.area,
        recv=recv.astype(np.int32),  # node ids < 2n
        send=send.astype(np.int32),
        values=values.astype(np.float32),  # Monte-Carlo estimates: float32 is ample
        options={"tol": tol, "samples": samples, "rays": rays},
        info=info,
    )


def _oracle(nodes: _Nodes, recv, send, node_max, node_spread, b_ref: float, tol: float):
    """(split, split the receiver, near) of candidate links (module docstring)."""
    d = np.linalg.norm(nodes.centre[send] - nodes.centre[recv], axis=1)
    rp, rq = nodes.radius[recv], nodes.radius[send]
    near = (d < NEAR * (rp + rq)) | (recv == send)
    gap = np.maximum(d - rp - rq, 1e-150)  # near pairs: F^ = 1 below in any case
    f_hat = np.where(near, 1.0, np.minimum(1.0, nodes.area[send] / (math.pi * gap * gap)))
    # How much the gathered light varies across the receiver (geometry; any receiver
    # whose normals spread) and how far the sender's radiosity is from uniform.
    d = np.maximum(d, 1e-300)  # a self-link's d = 0: near
    g_p = np.where(near | (nodes.cone[recv] < CONE), 1.0, np.minimum(1.0, SPREAD * rp / d))
    g_q = np.where(near | (nodes.cone[send] < CONE), 1.0, np.minimum(1.0, SPREAD * rq / d))
    scale = nodes.rho[recv] * f_hat / b_ref
    err_p = scale * node_max[send] * g_p
    err_q = scale * node_spread[send] * g_q
    leaf_p, leaf_q = nodes.level[recv] == 0, nodes.level[send] == 0
    # Near pairs are split down to patches, whose exchange the hemisphere rays estimate.
    want_p = ((err_p > tol) | near) & ~leaf_p
    want_q = ((err_q > tol) | near) & ~leaf_q
    larger = nodes.area[recv] >= nodes.area[send]
    split_p = want_p & (~want_q | np.where(near, larger, err_p >= err_q))
    return want_p | want_q, split_p, near


def _facing_away(nodes: _Nodes, recv, send) -> np.ndarray:
    """Pairs that exchange no light: a planar node and the other wholly behind or in its
    plane (up to the other's bounding sphere), or two planar nodes in one plane."""
    out = np.zeros(len(recv), dtype=bool)
    for a, b in ((recv, send), (send, recv)):
        k = np.flatnonzero(nodes.planar[a])  # only planar nodes have a plane to test
        pa, pb = a[k], b[k]
        h = np.einsum("ij,ij->i", nodes.normal[pa], nodes.centre[pb]) - nodes.offset[pa]
        out[k] |= h + nodes.radius[pb] <= 1e-9 * (1 + np.abs(nodes.offset[pa]))
    k = np.flatnonzero(nodes.planar[recv] & nodes.planar[send] & ~out)
    pr, ps = recv[k], send[k]
    same = np.einsum("ij,ij->i", nodes.normal[pr], nodes.normal[ps]) > 1 - 1e-9
    same &= np.abs(nodes.offset[pr] - nodes.offset[ps]) <= 1e-6 * (1 + np.abs(nodes.offset[pr]))
    out[k[same]] = True
    return out


def _split(recv, send, split_p, nodes, offsets, order, sizes):
    """Candidates replacing the links (recv, send): the receiver's children with the sender
    where ``split_p``, else the sender's children with the receiver; both nodes' children
    for a self-link."""
    if len(recv) == 0:
        return recv, send
    self_link = recv == send
    split_r = split_p & ~self_link
    out_r, out_s = [], []
    sl = np.flatnonzero(self_link)
    if len(sl):
        a, b = _children(recv[sl], nodes, offsets, order, sizes)
        for x in (a, b):
            for y in (a, b):
                ok = (x >= 0) & (y >= 0)
                out_r.append(x[ok])
                out_s.append(y[ok])
    sr = np.flatnonzero(split_r)
    if len(sr):
        a, b = _children(recv[sr], nodes, offsets, order, sizes)
        for x in (a, b):
            ok = x >= 0
            out_r.append(x[ok])
            out_s.append(send[sr][ok])
    ss = np.flatnonzero(~split_r & ~self_link)
    if len(ss):
        a, b = _children(send[ss], nodes, offsets, order, sizes)
        for y in (a, b):
            ok = y >= 0
            out_r.append(recv[ss][ok])
            out_s.append(y[ok])
    return np.concatenate(out_r), np.concatenate(out_s)
