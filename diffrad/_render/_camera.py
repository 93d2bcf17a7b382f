"""Pixel-to-patch weights P of a sensor: ``image = P B``, linear in the radiosity B.

``diffrad.render`` shows a solution through ``mi.render`` with the scene's own sensor, film,
reconstruction filter and sample count. Every step of that image is linear in B: a camera
sample returns the radiance B/pi of the patch it hits (flat) or a barycentric mix of
area-weighted vertex means (smooth), the film splats it with the filter weights
w(p, s), and develops pixel p as sum_s w(p, s) L_s / sum_s w(p, s). ``camera_weights``
builds that linear map once per geometry and sensor, so a fit never traces a camera ray.

How the weights are obtained (method "replay"): the camera samples of ``mi.render`` are
*replayed* rather than re-drawn. For each render pass this module clones the sensor's
sampler, gives it the pass's sample count and seeds it exactly as Mitsuba's
``SamplingIntegrator::render`` does for the JIT variants (one wavefront, ``seed(seed,
width * height * spp)``), takes the sub-pixel offsets from ``next_2d()``, generates the rays
with ``sensor.sample_ray_differential`` on the same film-space positions, and intersects them
with the same patch mesh as ``diffrad.render``. The filter weights are the film's own
``rfilter.eval`` on the footprint Mitsuba's ``ImageBlock.put`` splats to (the box filter's
special case included: the sample lands on its own pixel with weight 1). Rays, hits and
weights are therefore those of the render itself, and ``P B`` equals ``render`` up to float32
rounding of the render's own accumulation (``tests/test_fit.py`` checks this pixel by pixel).
The replay depends on Mitsuba's JIT render loop (sample order, seeding, sampler dimensions);
should a Mitsuba release change it, that test fails rather than the fit drifting silently.
Tracing the film's sample positions ourselves was the alternative; it would match the render
only statistically, not to float precision.

**Textures** (``_texture``): at a camera sample on a textured shape the render shows
B(x) = E(x) + r(x) (B - E_i). On a patch that emits nothing that is r(x) B, so the sample's
entries of P take the factor r(x) = rho(x) / rho_i, per channel, and P B stays exact. On an
emitting patch B(x) = r B + (e - r) E_i is affine in B, with E_i (a fit parameter) in the
offset; its entries take e(x) = L_e(x) / L_e,i instead, exact where the patch reflects nothing
(B = E_i) or r = e, and otherwise the approximation that remains: the reflected part B - E_i
of a textured emitter shows its emission texture instead of its reflectance texture (and an
untextured light that reflects through a textured reflectance shows that part flat). A
coloured texture makes the factors differ between channels: ``pixel_tint`` holds them, as
it holds the per-channel weights of a coloured specular chain (a conductor's Fresnel).

P is stored factored as P = P_slot W: P_slot maps pixels to "slots" (patches for flat
shading; vertex sides for smooth shading) and W maps slots to patches (identity for flat,
the area-weighted vertex means of ``diffrad._render._shading.vertex_radiosity`` for smooth).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np
import scipy.sparse as sp

from .._core._errors import DiffradError, OptionError
from .._core._progress import progress
from .._formfactors._specular import DEFAULT_MAX_BOUNCES, coloured_objects, transport
from .._formfactors._tracing import TraceScene
from .._patches._mesh import Patches
from ._eyepass import eye_rng
from ._passes import pass_counts, pass_seed, sensor_of
from ._shading import environment_radiance
from ._texture import TextureDetail


@dataclass(frozen=True, eq=False)
class CameraWeights:
    """image (H, W, 3) = P B with P = P_slot @ W; all entries float64.

    ``pixel_indptr`` / ``pixel_slot`` / ``pixel_weight``: P_slot in CSR form over pixels
    (row-major, H * W rows). ``slot_patch`` / ``slot_weight`` / ``slot_index``: W as a list
    of (slot, patch, weight) entries.
    """

    height: int
    width: int
    n_patches: int
    n_slots: int
    pixel_indptr: np.ndarray  # (H*W + 1,) int64
    pixel_slot: np.ndarray  # (nnz,) int64
    pixel_weight: np.ndarray  # (nnz,) float64
    slot_index: np.ndarray  # (m,) int64 row of W
    slot_patch: np.ndarray  # (m,) int64 column of W
    slot_weight: np.ndarray  # (m,) float64
    sensor: int
    spp: int
    seed: int
    smooth: bool
    seconds: float
    # (H, W, 3) radiance of the environment where camera rays leave the scene (constant in
    # B: the image is P B + background), or None in a scene without an environment.
    background: np.ndarray | None = None
    # (nnz, 3) per-channel factors of ``pixel_weight`` where a coloured texture's detail
    # makes P's entries differ between channels (``pixel_weight`` is then their channel
    # mean), or None: every entry the same in R, G and B.
    pixel_tint: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def nnz(self) -> int:
        return len(self.pixel_slot)

    @property
    def pixel_rows(self) -> np.ndarray:
        return np.repeat(np.arange(self.height * self.width), np.diff(self.pixel_indptr))

    def slots(self, radiosity: np.ndarray) -> np.ndarray:
        """(n_slots, 3): W B."""
        radiosity = np.asarray(radiosity, dtype=np.float64)
        return np.stack(
            [
                np.bincount(
                    self.slot_index,
                    self.slot_weight * radiosity[self.slot_patch, c],
                    minlength=self.n_slots,
                )
                for c in range(3)
            ],
            axis=1,
        )

    def image(self, radiosity: np.ndarray, *, background: bool = True) -> np.ndarray:
        """(H, W, 3) float64 image of a radiosity solution (n, 3), as ``diffrad.render``
        (without the sky where ``background`` is False: P B alone)."""
        radiosity = np.asarray(radiosity, dtype=np.float64)
        if radiosity.shape != (self.n_patches, 3):
            raise DiffradError(
                f"radiosity of shape {radiosity.shape}: expected ({self.n_patches}, 3)"
            )
        s = self.slots(radiosity)
        rows = self.pixel_rows
        npix = self.height * self.width
        img = np.stack(
            [np.bincount(rows, self.channel_weight(c) * s[self.pixel_slot, c], npix)
             for c in range(3)],
            axis=1,
        ).reshape(self.height, self.width, 3)  # fmt: skip
        return img if self.background is None or not background else img + self.background

    def channel_weight(self, c: int) -> np.ndarray:
        """(nnz,) P_slot's entries in channel ``c``."""
        if self.pixel_tint is None:
            return self.pixel_weight
        return self.pixel_weight * self.pixel_tint[:, c]

    def matrix_entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixel, patch, weight) of the composed P = P_slot W, duplicates summed; weight is
        (k, 3), one per channel, where ``pixel_tint`` is set."""
        order = np.argsort(self.slot_index, kind="stable")
        si, sp, sw = self.slot_index[order], self.slot_patch[order], self.slot_weight[order]
        start = np.searchsorted(si, np.arange(self.n_slots))
        count = np.bincount(si, minlength=self.n_slots)
        rows = self.pixel_rows
        reps = count[self.pixel_slot]
        pix = np.repeat(rows, reps)
        weight = self.pixel_weight
        if self.pixel_tint is not None:
            weight = weight[:, None] * self.pixel_tint
        wgt = np.repeat(weight, reps, axis=0)
        offs = np.arange(len(pix)) - np.repeat(np.cumsum(reps) - reps, reps)
        k = np.repeat(start[self.pixel_slot], reps) + offs
        n = self.n_patches
        key = pix * n + sp[k]
        uniq, inverse = np.unique(key, return_inverse=True)
        if wgt.ndim == 1:
            return uniq // n, uniq % n, np.bincount(inverse, wgt * sw[k], len(uniq))
        total = [np.bincount(inverse, wgt[:, c] * sw[k], len(uniq)) for c in range(3)]
        return uniq // n, uniq % n, np.stack(total, axis=1)


def _slot_matrix(patches: Patches, smooth: bool):
    """W as (slot, patch, weight): identity (flat) or the vertex means (smooth)."""
    n = patches.n
    if not smooth:
        idx = np.arange(n, dtype=np.int64)  # a slot per patch
        return n, idx, idx.copy(), np.ones(n)
    nv = len(patches.vertices)
    member_patch, tri = patches.members()  # a merged patch's value on each of its triangles
    corners = patches.faces[tri]  # (m, 3)
    slot = (corners + nv * (patches.patch_side[member_patch] < 0)[:, None]).ravel()
    w = np.repeat(patches.member_area(), 3)
    total = np.bincount(slot, weights=w, minlength=2 * nv)
    patch = np.repeat(member_patch.astype(np.int64), 3)
    return 2 * nv, slot.astype(np.int64), patch, w / total[slot]


# Patches are Lambertian: the radiance a camera sample sees is B / pi.
RADIANCE_PER_RADIOSITY = 1.0 / math.pi


class _PixelAccumulator:
    """Collects (pixel * nslots + slot, weight) contributions and the filter weight per pixel.

    Each ``add`` is sorted by key (a shifted copy of a sorted list), so the final merge is a
    stable sort of few sorted runs."""

    def __init__(self, npix: int, nslots: int, n_patches: int | None = None):
        self.npix, self.nslots = npix, nslots
        self.n_patches = nslots if n_patches is None else n_patches  # flat shading's slots
        self.keys: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.weight = np.zeros(npix)
        self.background = np.zeros((npix, 3))

    def add(self, key: np.ndarray, value: np.ndarray) -> None:
        self.keys.append(key)
        self.vals.append(value)

    def finish(self, scale: float):
        """Entries of this pass, divided by the pass's weight per pixel and scaled."""
        key, val = _reduce_sorted_runs(self.keys, self.vals)
        w = self.weight[key // self.nslots]
        keep = w > 0  # a pixel no sample reached develops to 0, as in the film
        sky = scale * self.background / np.maximum(self.weight, np.finfo(float).tiny)[:, None]
        w = w[keep].reshape((-1,) + (1,) * (val.ndim - 1))  # per channel if val is (m, 3)
        return key[keep], (scale * RADIANCE_PER_RADIOSITY) * val[keep] / w, sky


def _reduce_sorted_runs(keys: list[np.ndarray], vals: list[np.ndarray]):
    """Sum values of equal keys over lists that are each sorted (timsort merges the runs)."""
    if not keys:
        return np.zeros(0, np.int64), np.zeros(0)
    key = np.concatenate(keys)
    val = np.concatenate(vals)
    if not len(key):  # no sample reached a patch (a view of the sky alone)
        return key.astype(np.int64), val
    order = np.argsort(key, kind="stable")
    key, val = key[order], val[order]
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    return key[start], np.add.reduceat(val, start) if len(val) else val


def _replay_pass(
    scene, sensor, count: int, seed: int, smooth: bool, acc: _PixelAccumulator, tables,
    on_samples=None,
):  # fmt: skip
    """Replay one ``mi.render`` pass of ``count`` spp; add its samples to ``acc``.

    ``on_samples`` (flat shading only) keys the entries by *sample group* instead of by
    patch: a group is the samples of one pixel cell (their footprint origin) that show one
    patch, its key ``origin * n_patches + patch`` (``acc.nslots`` must be the number of
    origins times n_patches). It is called once with (sample indices, their group keys,
    the Dr.Jit arrays ``tri``, ``uv``, ``front``, ``patch`` of the whole wavefront) of the
    samples that show a patch: what ``_gather_camera`` gathers from."""
    trace, faces, nv, detail, grey = tables
    sides = trace.sides
    film = sensor.film()
    rfilter = film.rfilter()
    crop = np.array(film.crop_size(), dtype=np.int64)
    crop_off = np.array(film.crop_offset(), dtype=np.int64)
    size = crop.copy()
    border = int(rfilter.border_size()) if film.sample_border() else 0
    size += 2 * border
    wavefront = int(size[0] * size[1] * count)
    if wavefront > 0xFFFFFFFF:
        raise DiffradError(
            f"{count} spp at {size[0]}x{size[1]} exceed Mitsuba's 2^32 samples per pass"
        )

    # -- the sampler, exactly as SamplingIntegrator::render seeds it (JIT variants)
    sampler = sensor.sampler().clone()
    sampler.set_sample_count(count)
    sampler.set_samples_per_wavefront(count)
    sampler.seed(seed, wavefront)
    idx = dr.arange(mi.UInt32, wavefront) // count
    pos = mi.Vector2i()
    pos.y = mi.Int32(idx // int(size[0]))
    pos.x = mi.Int32(idx) - pos.y * int(size[0])
    pos -= border
    pos += mi.Vector2i(*(int(c) for c in crop_off))
    sample_pos = mi.Vector2f(pos) + sampler.next_2d()
    scale = mi.ScalarVector2f(1.0 / crop[0], 1.0 / crop[1])
    offset = -mi.ScalarVector2f(float(crop_off[0]), float(crop_off[1])) * scale
    adjusted = dr.fma(sample_pos, scale, offset)
    aperture = mi.Point2f(0.5)
    if sensor.needs_aperture_sample():
        aperture = sampler.next_2d()
    shutter = mi.Float(sensor.shutter_open())
    if sensor.shutter_open_time() > 0:
        shutter += sampler.next_1d() * sensor.shutter_open_time()
    wavelength = mi.Float(0.0)
    if mi.is_spectral:
        wavelength = sampler.next_1d()
    ray, _ = sensor.sample_ray_differential(shutter, wavelength, adjusted, aperture)

    chain = None  # (3, wavefront) per-channel weights of coloured specular chains
    if trace.specular:
        # -- what EyePassIntegrator.sample sees: its random stream, then the specular chain
        eye = transport(trace, ray, eye_rng(sampler, wavefront), DEFAULT_MAX_BOUNCES)
        tri, front, patch, uv = eye.tri, eye.front, eye.patch, eye.uv
        shown = patch >= 0
        # A coloured chain (a conductor's Fresnel, tinted glass) weighs each channel on its
        # own: its weights go per channel into ``tint``, as a coloured texture's do.
        # (seen_patches, grey=False, wants the patches reached, not the chains' weights.)
        if grey and coloured_objects(trace, eye.bad):
            dr.eval(eye.weight)
            chain = np.array(eye.weight, dtype=np.float64)  # (3, wavefront)
            throughput = dr.full(mi.Float, 1.0, wavefront)
        else:
            throughput = eye.weight.x if grey else dr.max(eye.weight)
        sky = eye.throughput * environment_radiance(trace.environments, eye.ray.d, eye.escaped)
    else:
        # -- what RadiosityIntegrator.sample sees
        hit = scene.ray_intersect_preliminary(ray, coherent=True)
        valid = hit.is_valid()
        tri = dr.select(valid, hit.prim_index, 0)
        front, patch = sides.patch(ray.d, tri)
        shown = valid & (patch >= 0)
        uv = hit.prim_uv
        throughput = dr.full(mi.Float, 1.0, wavefront)
        sky = environment_radiance(trace.environments, ray.d, ~valid)
    # -- a textured shape's detail at the sample: a factor per channel (``_texture``)
    tint = None if chain is None else chain.T
    if detail.enabled:
        factor = detail.camera_factor(tri, uv.x, uv.y, patch, shown)
        dr.eval(factor)
        f = np.array(factor, dtype=np.float64)  # (3, wavefront)
        if chain is None and np.array_equal(f[0], f[1]) and np.array_equal(f[0], f[2]):
            throughput = throughput * factor.x  # grey detail: still one weight per sample
        else:
            tint = f.T if chain is None else (chain * f).T
    slots, bary = [], []
    if smooth:
        side = dr.select(front, 0, nv)
        b1, b2 = uv.x, uv.y
        for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
            slots.append(mi.Int32(dr.gather(mi.UInt32, faces, tri * 3 + k) + side))
            bary.append(mi.Float(w) * throughput)
    else:
        slots.append(patch)
        bary.append(throughput)
    slots = [dr.select(shown, s, -1) for s in slots]

    # -- the footprint ImageBlock.put splats to
    box = rfilter.is_box_filter()
    if box:
        base = mi.Vector2i(pos)  # box filter: Mitsuba puts the sample at its pixel corner
        taps_x = taps_y = [dr.full(mi.Float, 1.0, wavefront)]
    else:
        n = math.ceil(rfilter.radius() - 0.5)
        base = mi.Vector2i(dr.floor(sample_pos)) - n
        rel = mi.Vector2f(base) + 0.5 - sample_pos
        taps_x = [rfilter.eval(rel.x + t) for t in range(2 * n + 1)]
        taps_y = [rfilter.eval(rel.y + t) for t in range(2 * n + 1)]
    # The film's weight channel: every sample adds its filter weights, hit or miss.
    width, height = int(crop[0]), int(crop[1])
    T = len(taps_x)
    local = base - mi.Vector2i(*(int(c) for c in crop_off))
    wsum = dr.zeros(mi.Float64, width * height)
    bg = dr.zeros(mi.Float64, 3 * width * height) if trace.environments else None
    for dy in range(T):
        for dx in range(T):
            px, py = local.x + dx, local.y + dy
            inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
            index = mi.UInt32(dr.select(inside, py * width + px, 0))
            w = mi.Float64(taps_x[dx] * taps_y[dy])
            dr.scatter_reduce(dr.ReduceOp.Add, wsum, w, index, inside)
            if bg is not None:  # the sky these samples see, splatted like their weight
                for c in range(3):
                    value = w * mi.Float64(sky[c])
                    dr.scatter_reduce(dr.ReduceOp.Add, bg, value, index * 3 + c, inside)
    hit_side = (tri, front) if smooth else ()  # smooth: the sort key is the triangle side
    dr.eval(local, taps_x, taps_y, slots, bary, wsum, bg, *hit_side)
    acc.weight += wsum.numpy()
    if bg is not None:
        acc.background += bg.numpy().reshape(-1, 3)

    # Stage 1: group the samples by footprint origin and the triangle side they hit (which
    # fixes their slots); every sample of a group lands on the same pixels with every
    # filter tap. Sorting samples, not (sample, corner) rows by slot as before, takes a third
    # of the rows; the key is made in Dr.Jit (one array to the host instead of eight), and
    # samples that show no patch sort last (key 2^64 - 1).
    stride = width + 2 * T
    span = 2 * (dr.width(faces) // 3) if smooth else max(acc.n_patches, 1)
    code = (2 * mi.UInt64(tri) + dr.select(front, 1, 0)) if smooth else mi.UInt64(slots[0])
    origin = mi.UInt64(mi.Int32(local.y) + T) * stride + mi.UInt64(mi.Int32(local.x) + T)
    key = dr.select(slots[0] >= 0, origin * span + code, 0xFFFFFFFFFFFFFFFF)
    key = key.numpy()
    order = np.argsort(key)
    key = key[order]
    m = int(np.searchsorted(key, np.uint64(0xFFFFFFFFFFFFFFFF)))
    if m == 0:
        return
    keep, key = order[:m], key[:m]  # the samples that show a patch, sorted by key
    del order
    step = key[1:] != key[:-1]
    first = np.flatnonzero(np.concatenate([[True], step]))
    run = np.cumsum(np.concatenate([[False], step]), dtype=np.int64)  # group of each sample
    origin = (key[first] // np.uint64(span)).astype(np.int64)
    lead = mi.UInt32(keep[first].astype(np.uint32))  # a sample of each group: its slots
    slot = [dr.gather(mi.Int32, v, lead).numpy().astype(np.int64) for v in slots]
    del key, step, lead
    if on_samples is not None:
        group = origin * acc.n_patches + slot[0]
        on_samples(keep, group[run], tri, uv, front, patch)
        slot = [group]

    # Stage 2 (Dr.Jit): per group, corner, tap (and channel, C = 3 where a coloured texture
    # tints the samples) the sum of barycentric weight x filter weight.
    K, taps2 = len(slot), T * T
    C = 1 if tint is None else 3
    width_group = K * taps2 * C
    # Lanes in sorted order: a group's samples are adjacent, summed before one atomic add
    # (ReduceMode.Local: ~2x faster than Auto here, ~10x than Direct).
    perm = mi.UInt32(keep.astype(np.uint32))
    target = mi.UInt32(run.astype(np.uint32)) * width_group
    del run
    buf = dr.zeros(mi.Float64, len(first) * width_group)
    # Gathered in float32, then widened: a widened source would be materialised first (13
    # fresh arrays of 4M doubles at 64 spp: page faults cost more than the sums).
    tx = [mi.Float64(dr.gather(mi.Float, t, perm)) for t in taps_x]
    ty = [mi.Float64(dr.gather(mi.Float, t, perm)) for t in taps_y]
    for c in range(C):
        tc = None if tint is None else mi.Float64(tint[keep, c])
        for k in range(K):
            bw = mi.Float64(dr.gather(mi.Float, bary[k], perm))
            bw = bw if tc is None else bw * tc
            for dy in range(T):
                wy = ty[dy] * bw
                for dx in range(T):
                    at = target + ((k * T + dy) * T + dx) * C + c
                    dr.scatter_reduce(dr.ReduceOp.Add, buf, tx[dx] * wy, at,
                                      mode=dr.ReduceMode.Local)  # fmt: skip
    buf = buf.numpy().reshape(len(first) * K, taps2 * C)  # rows (group, corner)

    # Stage 3 (numpy): merge the rows of equal (origin, slot) (triangles share vertices),
    # then each tap's rows go to pixel origin + (dx, dy); each tap's list stays sorted by
    # (pixel, slot), and the accumulator merges the sorted runs.
    key = np.repeat(origin, K) * acc.nslots + np.stack(slot, axis=1).ravel()
    uniq, inverse = np.unique(key, return_inverse=True)
    # The sum over rows of equal key as a sparse product (10x numpy's reduceat over rows).
    merge = sp.csr_matrix((np.ones(len(key)), (inverse, np.arange(len(key)))),
                          shape=(len(uniq), len(key)))  # fmt: skip
    vals_all = (merge @ buf).reshape(len(uniq), taps2, C)
    del buf, key, inverse, merge
    u_origin, u_slot = uniq // acc.nslots, uniq % acc.nslots
    u_y = u_origin // stride - T
    u_x = u_origin % stride - T
    for dy in range(T):
        py = u_y + dy
        for dx in range(T):
            px = u_x + dx
            vals = vals_all[:, dy * T + dx, 0] if C == 1 else vals_all[:, dy * T + dx]
            nonzero = vals != 0 if C == 1 else np.any(vals != 0, axis=1)
            ok = (px >= 0) & (px < width) & (py >= 0) & (py < height) & nonzero
            acc.add((py * width + px)[ok] * acc.nslots + u_slot[ok], vals[ok])


def footprint_origins(sensor) -> int:
    """How many footprint origins (pixel cells, the film's border included) a pass of
    ``sensor`` can splat from: the range of ``_replay_pass``'s ``origin``."""
    film = sensor.film()
    rfilter = film.rfilter()
    taps = 1 if rfilter.is_box_filter() else 2 * math.ceil(rfilter.radius() - 0.5) + 1
    width, height = (int(c) for c in film.crop_size())
    return (width + 2 * taps) * (height + 2 * taps)


def camera_weights(
    patches: Patches,
    mi_scene,
    *,
    sensor: int = 0,
    spp: int | None = None,
    smooth: bool = True,
    seed: int = 0,
    show_progress: bool = False,
) -> CameraWeights:
    """P of sensor ``sensor`` such that ``P.image(B)`` equals ``diffrad.render(patches, B,
    mi_scene, sensor=..., spp=..., smooth=..., seed=..., direct="patch")`` (same passes, seeds
    and filter; the direct light per patch, as the solve has it). With specular objects it
    follows diffrad's eye pass (``eye_pass="diffrad"``): the image is still linear in B,
    each sample weighted by its specular chain's throughput."""
    t0 = time.perf_counter()
    nslots, s_idx, s_patch, s_w = _slot_matrix(patches, smooth)
    r = replay(patches, mi_scene, sensor=sensor, spp=spp, smooth=smooth, seed=seed,
               nslots=nslots, show_progress=show_progress)  # fmt: skip
    return r.weights(patches, nslots, s_idx, s_patch, s_w, time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class Replayed:
    """The entries (pixel, slot, weight) of every pass of a sensor, reduced: what
    ``camera_weights`` packs (``_gather_camera`` takes sample groups for slots)."""

    height: int
    width: int
    spp: int
    sensor: int
    seed: int
    smooth: bool
    pixel: np.ndarray  # (nnz,) int64, sorted
    slot: np.ndarray  # (nnz,) int64
    weight: np.ndarray  # (nnz,) float64: the channel mean where ``tint`` is set
    tint: np.ndarray | None  # (nnz, 3) or None
    background: np.ndarray | None  # (H, W, 3) or None

    def weights(self, patches, nslots, s_idx, s_patch, s_w, seconds) -> CameraWeights:
        npix = self.height * self.width
        indptr = np.zeros(npix + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.pixel, minlength=npix), out=indptr[1:])
        return CameraWeights(
            height=self.height,
            width=self.width,
            n_patches=patches.n,
            n_slots=nslots,
            pixel_indptr=indptr,
            pixel_slot=self.slot,
            pixel_weight=self.weight,
            slot_index=s_idx,
            slot_patch=s_patch,
            slot_weight=s_w,
            sensor=self.sensor,
            spp=self.spp,
            seed=self.seed,
            smooth=self.smooth,
            seconds=seconds,
            background=self.background,
            pixel_tint=self.tint,
        )


def split_tint(val: np.ndarray):
    """(m, 3) per-channel weights -> (their channel mean, the factors per channel)."""
    mean = val.mean(axis=1)
    safe = np.where(mean != 0, mean, 1.0)[:, None]
    return mean, np.where(mean[:, None] != 0, val / safe, 0.0)


def replay(
    patches: Patches,
    mi_scene,
    *,
    sensor: int,
    spp: int | None,
    smooth: bool,
    seed: int,
    nslots: int,
    show_progress: bool = False,
    on_pass=None,
    desc: str = "camera",
    grey: bool = True,
) -> Replayed:
    """Replay the passes of ``diffrad.render`` (``_replay_pass``); ``on_pass(k, count,
    trace)`` returns pass k's ``on_samples`` (flat shading keyed by sample group)."""
    cam = sensor_of(mi_scene, sensor)
    spp = spp or cam.sampler().sample_count()
    if not (isinstance(spp, int) and spp > 0):
        raise OptionError("spp", "must be a positive integer", spp)
    trace = TraceScene(patches, np.zeros(3), sensor=cam)  # as diffrad.render does
    scene = trace.scene
    trace_sensor = scene.sensors()[0]
    film = trace_sensor.film()
    width, height = (int(c) for c in film.crop_size())
    tables = (
        trace,
        mi.UInt32(patches.faces.astype(np.uint32).ravel()),
        len(patches.vertices),
        TextureDetail(patches),
        grey,
    )
    passes = pass_counts(spp)
    keys, vals = [], []
    npix = width * height
    background = np.zeros((npix, 3))
    bar = progress(passes, desc=desc, unit="pass", disable=not show_progress)
    for k, count in enumerate(bar):
        acc = _PixelAccumulator(npix, nslots, None if on_pass is None else patches.n)
        hook = None if on_pass is None else on_pass(k, count, trace)
        _replay_pass(scene, trace_sensor, count, pass_seed(seed, k), smooth, acc, tables, hook)
        key, val, sky = acc.finish(count / spp)
        keys.append(key)
        vals.append(val)
        background += sky
    if any(v.ndim == 2 for v in vals):  # a pass with coloured detail: all passes per channel
        vals = [v if v.ndim == 2 else np.repeat(v[:, None], 3, axis=1) for v in vals]
    uniq, val = _reduce_sorted_runs(keys, vals)
    val, tint = split_tint(val) if val.ndim == 2 else (val, None)
    return Replayed(
        height=height,
        width=width,
        spp=spp,
        sensor=sensor,
        seed=seed,
        smooth=smooth,
        pixel=uniq // nslots,
        slot=uniq % nslots,
        weight=val,
        tint=tint,
        background=background.reshape(height, width, 3) if trace.environments else None,
    )


def seen_patches(patches: Patches, mi_scene, *, sensor: int = 0, spp: int = 4) -> np.ndarray:
    """(n,) bool: the patches that some sample of ``spp`` per pixel of the sensor reaches
    (directly or through specular objects): what adaptive refinement refines for a view."""
    # Any chain counts, coloured (brass, gold) or not: only the patches reached matter.
    r = replay(patches, mi_scene, sensor=sensor, spp=spp, smooth=False, seed=0,
               nslots=patches.n, grey=False)  # fmt: skip
    seen = np.zeros(patches.n, dtype=bool)
    seen[r.slot[r.weight != 0]] = True
    return seen
