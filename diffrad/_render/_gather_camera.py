"""The final gather as a camera model: image = W L + bg, linear in the solution.

The plain view shows a patch's mean B at every point of it (``_camera``: image = P B). Where
light changes across a patch (near a lamp, along a shadow), that is the model's error, and a
fit that matches such images to photographs moves power between unknowns to explain it.
The final gather (``_eyepass``) instead computes B(x) = E_i + rho_i H(x) at each camera
sample x of patch i. This module writes that image as a sparse map of the solution, so a
fit evaluates it without tracing:

    image_p = sum_g W_pg L_g + bg_p,    L_g = E_i(g) + rho_i(g) (G_g X + D_g E + H_i(g)),

with X = [B; E] (n + n rows). A *group* g is the camera samples of one pixel cell that show
one patch i(g); W_pg is the summed film-filter weight of its samples on pixel p (the
replay of ``_camera``, so the samples, filter and specular chains are those of
``diffrad.render``; summed over a patch's groups W is the plain view's P again).

- D_g E is the emitters' light at the group's point in closed form: for each triangle of an
  emitter (a patch that emits, or whose emission a fit solves for), Lambert's contour
  integral (``_formfactors._analytic``) over the part in front of the point's horizon,
  times the unblocked fraction of shadow rays to it. No Monte-Carlo noise where nothing
  occludes, and no light choice by power (which would depend on the emission being fitted).
- G_g X is the mean over the group's samples of N cosine gather rays each, taking the
  reflected part of what a ray reaches: w_k r(y_k) (B_j - E_j) for patch j reached at y_k
  through a specular chain of throughput w_k (r, e: a texture's detail, ``_texture``), and
  w_k e(y_k) E_j where the chain has bounces (light through mirrors and glass, which shadow
  rays cannot follow). Rays that leave the scene take nothing: H holds the sky and the
  non-area lights. Where the dense D would be too large (pixels x emitters >
  DIRECT_MAX_ENTRIES), the rays take all of B instead (D = None), unbiased but noisier.

The light is evaluated once per group, at its samples' mean point, not per sample: exact
where it is linear across a pixel's footprint, second order in the footprint otherwise (a
footprint stretched along a grazing surface shows it; ``tests/test_gather_camera.py``).

Given E, rho and B the image is linear in each; a fit's gradient is W^T r pulled back to
E (directly, through D and through G's E columns), to rho (times G X + D E + H) and to B
(through G), then through the adjoint solve (``diffrad._inverse._model``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import drjit as dr
import mitsuba as mi
import numpy as np
import scipy.sparse as sp

from .._core._errors import DiffradError, OptionError
from .._formfactors._analytic import (
    _lambert_jit,
    clip_triangles,
    hammersley,
    pair_visibility,
    plane_tolerance,
    point_polygon,
    polygon_edges,
    shadow_rays_between,
)
from .._formfactors._specular import DEFAULT_MAX_BOUNCES, ray_rng, transport
from .._formfactors._tracing import _frac, _radical_inverse
from .._patches._mesh import Patches
from ._camera import CameraWeights, _reduce_sorted_runs, footprint_origins, replay, split_tint
from ._passes import sensor_of
from ._shading import SurfacePoints
from ._texture import TextureDetail

DEFAULT_GATHER_RAYS = 8  # gather rays per camera sample (the render's --final-gather default)
DEFAULT_SHADOW_RAYS = 1  # visibility rays per (group, emitter triangle)
DIRECT_MAX_ENTRIES = 2**24  # pixels x emitter patches up to which D is tabulated (~0.2 GB)
PAIR_CHUNK = 2**20  # (group, emitter triangle) pairs per Dr.Jit kernel


@dataclass(frozen=True, eq=False)
class GatherCamera:
    """image = W L + bg (module docstring). ``flat``: the plain view P of the same samples
    (P_pi = sum over the groups g of patch i of W_pg), for the fit's checks and masks."""

    flat: CameraWeights
    n_patches: int
    group_patch: np.ndarray  # (G,) int64: the patch each group's samples show
    group_samples: np.ndarray  # (G,) int64: its camera samples (over all passes)
    weight: tuple  # W: one (H*W, G) CSR matrix, or one per channel (coloured detail)
    gather: tuple  # G: one (G, 2n) CSR matrix over X = [B; E], or one per channel
    # D (G, len(emitters)): the emitters' light at each group's point in closed form (then G
    # holds only the reflected part B - E of what its rays reach), or None: G takes all of B.
    direct: np.ndarray | None
    emitters: np.ndarray  # (m,) int64: the patches whose E may be non-zero
    rays: int
    seconds: float

    @property
    def height(self) -> int:
        return self.flat.height

    @property
    def width(self) -> int:
        return self.flat.width

    @property
    def background(self):
        return self.flat.background

    @property
    def nnz(self) -> int:
        dense = 0 if self.direct is None else self.direct.size
        return int(sum(m.nnz for m in self.weight) + sum(m.nnz for m in self.gather) + dense)

    def reflected(self, B: np.ndarray, E: np.ndarray, H: np.ndarray | None) -> np.ndarray:
        """(G, 3): G_g X + H_i(g), what rho_i(g) multiplies in L_g."""
        X = np.concatenate([B, E])
        out = _apply(self.gather, X)
        if self.direct is not None:
            out = out + self.direct @ E[self.emitters]
        return out if H is None else out + H[self.group_patch]

    def radiance(self, E, rho, B, H=None) -> np.ndarray:
        """(G, 3): L_g."""
        gp = self.group_patch
        return E[gp] + rho[gp] * self.reflected(B, E, H)

    def image(self, E, rho, B, H=None, *, background: bool = True) -> np.ndarray:
        """(H, W, 3) float64: the gathered view of the solution B of emission E and
        reflectance rho (H: the patches' irradiance from non-area lights, or None)."""
        n = self.n_patches
        for name, a in (("emission", E), ("reflectance", rho), ("radiosity", B)):
            if np.shape(a) != (n, 3):
                raise DiffradError(f"{name} of shape {np.shape(a)}: expected ({n}, 3)")
        L = self.radiance(*(np.asarray(a, dtype=np.float64) for a in (E, rho, B)), H)
        img = _apply(self.weight, L).reshape(self.height, self.width, 3)
        if background and self.background is not None:
            img = img + self.background
        return img


def _apply(mats, X):
    """M X per channel: one matrix for all channels or one per channel."""
    if len(mats) == 1:
        return mats[0] @ X
    return np.stack([m @ X[:, c] for c, m in enumerate(mats)], axis=1)


class _Gathers:
    """Collects, pass by pass, the gather entries (group key, column of X, RGB weight) and
    the samples per group key."""

    def __init__(self, patches: Patches, rays: int, seed: int, max_bounces: int):
        self.n = patches.n
        self.rays, self.seed, self.max_bounces = rays, seed, max_bounces
        self.surface = SurfacePoints(patches)  # origin 0
        self.detail = TextureDetail(patches)
        self.emitter = np.zeros(patches.n, dtype=bool)  # set by gather_camera
        self.direct = False  # the emitters' light comes from ``_direct_table``, not the rays
        self.trace = None
        self.entries: list[tuple] = []  # per pass: (group key, column of X, [R, G, B])
        self.points: list[tuple] = []  # per pass: (group key, point, normal) per sample
        self.counts: list[tuple[np.ndarray, np.ndarray]] = []

    def on_pass(self, k: int, count: int, trace):
        self.trace = trace

        def on_samples(keep, group, tri, uv, front, patch):
            self._gather(k, trace, keep, group, tri, uv, front)

        return on_samples

    def _gather(self, k, trace, keep, group, tri_all, uv_all, front_all):
        idx = mi.UInt32(keep.astype(np.uint32))
        tri = dr.gather(mi.UInt32, tri_all, idx)
        uv = dr.gather(mi.Point2f, uv_all, idx)
        front = dr.gather(mi.Bool, front_all, idx)
        m = len(keep)
        x, nrm = self.surface.point(tri, uv), self.surface.normal(tri, front)
        # Flat: the closed-form light (``_direct_table``) clips at this plane, and its shadow
        # rays leave along this normal (the eye pass shades with vertex normals instead).
        origin = self.surface.leave(x, nrm)
        N = self.rays
        # Every (sample, ray) is one lane: sample s's ray r is lane s * N + r.
        lane = dr.arange(mi.UInt32, m * N)
        s = lane // N
        r = lane - s * N
        rng = ray_rng(lane, (self.seed * 65599 + k) & 0xFFFFFFFF)
        rot = ray_rng(s, (self.seed * 65599 + k + 0x9E37) & 0xFFFFFFFF)  # one per sample
        r0, r1 = rot.next_float32(), rot.next_float32()
        u = mi.Point2f(_frac((mi.Float(r) + 0.5) * (1.0 / N) + r0),
                       _frac(_radical_inverse(r) + r1))  # fmt: skip  # stratified per sample
        frame = mi.Frame3f(dr.gather(mi.Vector3f, nrm, s))
        d = frame.to_world(mi.warp.square_to_cosine_hemisphere(u))
        o = dr.gather(mi.Point3f, origin, s)
        g = transport(trace, mi.Ray3f(o, d), rng, self.max_bounces)
        reached = g.patch >= 0
        w = g.weight * (1.0 / N)
        ry = ey = dr.full(mi.Color3f, 1.0, m * N)
        if self.detail.enabled:
            ry, ey = self.detail.ratios(g.tri, g.uv.x, g.uv.y, g.patch, reached)
        # B_j and E_j of what a ray reaches: r B_j + (e - r) E_j, or with ``direct`` (the
        # emitters' E straight from the direct term) r (B_j - E_j), and e E_j only through
        # a specular chain (bounces > 0), which the direct term's shadow rays cannot follow.
        w_b = w * ry
        w_e = w * (dr.select(g.bounces > 0, ey, 0.0) - ry) if self.direct else w * (ey - ry)
        dr.eval(g.patch, w_b, w_e, x, nrm)
        j = g.patch.numpy().astype(np.int64)
        ok = j >= 0
        gk = np.repeat(group, N)[ok]
        col = j[ok]
        vals = [np.asarray(c.numpy())[ok] for c in (w_b.x, w_b.y, w_b.z)]
        ve = [np.asarray(c.numpy())[ok] for c in (w_e.x, w_e.y, w_e.z)]
        e_ok = self.emitter[col] & ((ve[0] != 0) | (ve[1] != 0) | (ve[2] != 0))
        gk = np.concatenate([gk, gk[e_ok]])
        col = np.concatenate([col, self.n + col[e_ok]])  # E_j: only emitters have one
        vals = [np.concatenate([v, e[e_ok]]) for v, e in zip(vals, ve, strict=True)]
        self.entries.append((gk, col, vals))
        self.counts.append(np.unique(group, return_counts=True))
        point, normal = (v.numpy().T.astype(np.float64) for v in (x, nrm))
        self.points.append((group, point, normal))


def _vec3(cls, a: np.ndarray):
    """(P, 3) float64 numpy -> a Dr.Jit float64 3-vector array."""
    return cls(*(mi.Float64(np.ascontiguousarray(a[:, c])) for c in range(3)))


def _lookup(gkeys: np.ndarray, keys: np.ndarray):
    """(row in the sorted ``gkeys`` of each key, whether it is there)."""
    pos = np.searchsorted(gkeys, keys)
    return pos, (pos < len(gkeys)) & (gkeys[np.minimum(pos, len(gkeys) - 1)] == keys)


def _direct_table(trace, patches: Patches, point, normal, emit, *, shadow_rays: int, seed: int):
    """(D (G, n_emit) float64, emitter patch ids): F(x_g -> triangle) by Lambert's contour
    formula (``_formfactors._analytic``) on each emitter triangle clipped to the half-space
    in front of x_g, times the unblocked fraction of ``shadow_rays`` rays to stratified
    points of the clipped part, summed over each emitter patch's triangles.

    Pairs whose triangle lies wholly above x_g's horizon (nearly all) are done in one Dr.Jit
    kernel per chunk; the few that cross it are clipped in numpy."""
    member_patch, member_tri = patches.members()
    on = emit[member_patch]
    e_patch, e_tri = member_patch[on], member_tri[on]
    corners = patches.vertices[patches.faces[e_tri]].astype(np.float64) - trace.origin
    back = patches.patch_side[e_patch] < 0
    corners[back] = corners[back][:, ::-1]  # wound counter-clockwise about the emitting side
    e_normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    e_normal /= np.maximum(np.linalg.norm(e_normal, axis=1, keepdims=True), 1e-300)
    emitters = np.flatnonzero(emit)
    column = np.searchsorted(emitters, e_patch)
    point = point - trace.origin
    G, T, M = len(point), len(e_tri), len(emitters)
    eps = plane_tolerance(patches)
    v = [_vec3(mi.Point3d, corners[:, k]) for k in range(3)]
    ne, col = _vec3(mi.Vector3d, e_normal), mi.UInt32(column.astype(np.uint32))
    xs, ns = _vec3(mi.Point3d, point), _vec3(mi.Vector3d, normal)
    table = dr.zeros(mi.Float64, G * M)
    crossing = []
    ux, uy = hammersley(max(shadow_rays, 1)).T
    for start in range(0, G * T, PAIR_CHUNK):
        pair = dr.arange(mi.UInt32, start, min(G * T, start + PAIR_CHUNK))
        g, t = pair // T, pair % T
        x, n = dr.gather(mi.Point3d, xs, g), dr.gather(mi.Vector3d, ns, g)
        a, b, c = (dr.gather(mi.Point3d, vk, t) for vk in v)
        nt = dr.gather(mi.Vector3d, ne, t)
        front = dr.dot(nt, x - a) > eps
        d = [dr.dot(n, p - x) for p in (a, b, c)]
        above = (d[0] > eps) & (d[1] > eps) & (d[2] > eps)
        some = (d[0] > eps) | (d[1] > eps) | (d[2] > eps)
        ok = front & above
        F = _lambert_jit(x, n, [a, b, c], [b, c, a], [ok, ok, ok])
        if shadow_rays:
            # Stratified points of the triangle, rotated per pair by a hash of it.
            h0 = mi.sample_tea_float32(g, t ^ mi.UInt32(seed & 0xFFFFFFFF))
            h1 = mi.sample_tea_float32(t, g ^ mi.UInt32((seed * 7 + 1) & 0xFFFFFFFF))
            free = dr.zeros(mi.Float64, dr.width(pair))
            for k in range(shadow_rays):
                u = mi.Point2f(_frac(float(ux[k]) + h0), _frac(float(uy[k]) + h1))
                w = mi.warp.square_to_uniform_triangle(u)
                y = a + mi.Float64(w.x) * (b - a) + mi.Float64(w.y) * (c - a)
                blocked = trace.scene.ray_test(shadow_rays_between(x, n, y, nt), ok)
                free += dr.select(blocked, 0.0, 1.0)
            F = F * free * (1.0 / shadow_rays)
        dr.scatter_reduce(dr.ReduceOp.Add, table, F, g * M + dr.gather(mi.UInt32, col, t), ok)
        cut = front & ~above & some
        crossing.append(dr.compress(cut).numpy().astype(np.int64) + start)
        dr.eval(table)
    D = table.numpy().reshape(G, M)
    cut = np.concatenate(crossing) if crossing else np.zeros(0, np.int64)
    if len(cut):  # clipped to the horizon in numpy
        g, t = cut // T, cut % T
        x, n = point[g], normal[g]
        poly, count, _ = clip_triangles(corners[t], n, x, eps)
        ok = count >= 3
        g, t, x, n, poly, count = g[ok], t[ok], x[ok], n[ok], poly[ok], count[ok]
        start_e, end_e, valid = polygon_edges(poly, count)
        F = point_polygon(x.T, n.T, start_e.transpose(1, 2, 0), end_e.transpose(1, 2, 0),
                          valid.T)  # fmt: skip
        if shadow_rays:  # from the point (a polygon of one point) to the clipped part
            here = np.repeat(x[:, None], 4, axis=1)
            F = F * pair_visibility(trace, g + seed * G, t, here, n, poly, e_normal[t],
                                    shadow_rays)  # fmt: skip
        np.add.at(D, (g, column[t]), F)
    return D, emitters


def gather_camera(
    patches: Patches,
    mi_scene,
    *,
    sensor: int = 0,
    spp: int | None = None,
    rays: int = DEFAULT_GATHER_RAYS,
    seed: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    emitters: np.ndarray | None = None,
    shadow_rays: int = DEFAULT_SHADOW_RAYS,
    show_progress: bool = False,
) -> GatherCamera:
    """The gathered view of sensor ``sensor`` as a map of the solution (module docstring):
    ``spp`` camera samples per pixel (the sensor's own count by default), ``rays`` gather
    rays from each. ``emitters`` (n,) bool: the patches whose E may be non-zero (default:
    those that emit; a fit adds the patches whose emission it fits)."""
    if not (isinstance(rays, int) and not isinstance(rays, bool) and rays > 0):
        raise OptionError("final_gather", "must be a positive integer", rays)
    t0 = time.perf_counter()
    n = patches.n
    cam = sensor_of(mi_scene, sensor)
    origins = footprint_origins(cam)
    nslots = origins * n
    if nslots * 2 * n >= 2**62:  # group keys times the columns of X must fit an int64
        raise DiffradError(
            f"the gather camera model of {n} patches at this film size exceeds its 64-bit "
            "indices: lower the resolution or the patch count"
        )
    gathers = _Gathers(patches, rays, seed, max_bounces)
    emit = patches.emission.max(axis=1) > 0
    if emitters is not None:
        emit = emit | np.asarray(emitters, dtype=bool)
    gathers.emitter = emit
    # The emitters' light in closed form where the dense (group x emitter) table D is
    # small enough: groups are about the pixels, so the film size decides it up front.
    width, height = (int(c) for c in cam.film().crop_size())
    n_emit = int(np.count_nonzero(emit))
    gathers.direct = 0 < n_emit and width * height * n_emit <= DIRECT_MAX_ENTRIES
    r = replay(patches, mi_scene, sensor=sensor, spp=spp, smooth=False, seed=seed,
               nslots=nslots, show_progress=show_progress, on_pass=gathers.on_pass,
               desc="gather camera")  # fmt: skip

    # Dense group ids over every group key that has pixel weights.
    gkeys = np.unique(r.slot)
    gid = np.searchsorted(gkeys, r.slot)
    G = len(gkeys)
    group_patch = gkeys % n
    samples = np.zeros(G, dtype=np.int64)
    for keys, counts in gathers.counts:
        pos, hit = _lookup(gkeys, keys)
        np.add.at(samples, pos[hit], counts[hit])

    # (m,) weights, or (m, 3) per channel where a coloured texture tints them
    weight = r.weight if r.tint is None else r.weight[:, None] * r.tint
    W = tuple(
        sp.csr_matrix((w, (r.pixel, gid)), shape=(r.height * r.width, G))
        for w in ([weight] if weight.ndim == 1 else weight.T)
    )

    gk = np.concatenate([e[0] for e in gathers.entries] or [np.zeros(0, np.int64)])
    col = np.concatenate([e[1] for e in gathers.entries] or [np.zeros(0, np.int64)])
    chans = [np.concatenate([e[2][c] for e in gathers.entries] or [np.zeros(0, np.float32)])
             for c in range(3)]  # fmt: skip
    del gathers.entries
    pos, hit = _lookup(gkeys, gk)
    rows, col = pos[hit], col[hit]
    grey = np.array_equal(chans[0], chans[1]) and np.array_equal(chans[0], chans[2])
    mean = sp.diags(1.0 / np.maximum(samples, 1))  # the mean over each group's samples
    gather = tuple(
        mean @ sp.csr_matrix((c[hit].astype(np.float64), (rows, col)), shape=(G, 2 * n))
        for c in (chans[:1] if grey else chans)
    )  # duplicates summed by the CSR conversion
    del gk, col, chans, pos, hit, rows

    # Each group's point and normal: the mean over its samples.
    point = np.zeros((G, 3))
    normal = np.zeros((G, 3))
    for keys, x, nrm in gathers.points:
        pos, hit = _lookup(gkeys, keys)
        np.add.at(point, pos[hit], x[hit])
        np.add.at(normal, pos[hit], nrm[hit])
    del gathers.points
    point /= np.maximum(samples, 1)[:, None]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    direct = None
    if gathers.direct:
        direct = _direct_table(gathers.trace, patches, point, normal, emit,
                               shadow_rays=shadow_rays, seed=seed)  # fmt: skip

    # The plain view of the same samples: W summed over each patch's groups.
    flat_key = r.pixel * n + group_patch[gid]
    order = np.argsort(flat_key, kind="stable")
    fk, fv = _reduce_sorted_runs([flat_key[order]], [weight[order]])
    f_weight, f_tint = (fv, None) if r.tint is None else split_tint(fv)
    idx = np.arange(n, dtype=np.int64)
    flat_r = replace(r, pixel=fk // n, slot=fk % n, weight=f_weight, tint=f_tint)
    seconds = time.perf_counter() - t0
    flat = flat_r.weights(patches, n, idx, idx.copy(), np.ones(n), seconds)
    return GatherCamera(
        flat=flat,
        n_patches=n,
        group_patch=group_patch,
        group_samples=samples,
        weight=W,
        gather=gather,
        direct=None if direct is None else direct[0],
        emitters=np.flatnonzero(emit) if direct is None else direct[1],
        rays=rays,
        seconds=seconds,
    )
