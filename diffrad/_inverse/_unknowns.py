"""The unknowns of a map fit: which patches take which fitted value, and the priors on them.

A ``Block`` is one fitted quantity (emission or reflectance) over some shapes, in groups of
patches that share one RGB value: a whole shape (``per_shape``, today's unknowns), one
triangle of a mapped shape (a map: every patch is an unknown), or one texel of a W x H grid
laid on a mapped shape's texture coordinates (a grid map: a patch takes the mean of the texels
under it, at the points where diffrad's patches average a texture, ``TEXTURE_SAMPLES`` per
triangle, so that the fit's patches are those of the fitted scene with the W x H bitmap).
Emission groups hold front sides only (an area emitter emits from its front); reflectance
groups hold both sides of a triangle, because a texture, and so a fitted map, describes the
surface, not one side.

The smoothness prior of a map is the discrete Dirichlet energy
    R = 1/2 sum_(i,j adjacent) (l_ij / d_ij) |x_i - x_j|^2
(l_ij the length of the groups' shared boundary, d_ij the distance between their centroids: the
two-point flux approximation of 1/2 int |grad x|^2 dA, which in 2-D does not change with the
mesh's resolution or the surface's size). The sparsity prior is the area-weighted L1 norm,
R = sum_i A_i x_i / sum_i A_i, linear because the unknowns are non-negative. The total
variation prior, R = sum_(i,j adjacent) l_ij |x_i - x_j| (smoothed within a small delta), is
the perimeter-weighted jump, the discrete int |grad x| dA: it keeps a map piecewise constant
(panels, windows) where the Dirichlet energy would blur their edges.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import trimesh.graph

from .._core._errors import DiffradError
from .._formfactors._direct import DEFAULT_LIGHT_SAMPLES, compute_direct_light
from .._patches._mesh import TEXTURE_SAMPLES, Patches, triangle_points
from .._scene._emitters import classify, environments
from ._shapes import shape_lookup

QUANTITIES = ("emission", "reflectance")
PRIORS = ("auto", "smooth", "sparse", "tv", "none")


def prior_kind(block: Block, prior: str) -> str:
    """The prior on ``block``: none on per-shape values; "auto" is sparse on emission maps
    (a surface's light is where its lamps are, most of it is dark) and smooth on
    reflectance maps (materials vary gradually between their edges)."""
    if not block.per_patch or prior == "none":
        return "none"
    if prior == "auto":
        return "sparse" if block.quantity == "emission" else "smooth"
    return prior


@dataclass(frozen=True, eq=False)
class Block:
    """One fitted quantity over ``shape_ids``: group g's value (RGB) goes to the patches
    ``entry_patch[entry_group == g]``."""

    quantity: str  # "emission" or "reflectance"
    shape_ids: tuple[str, ...]
    per_patch: bool  # a map (one group per triangle) or one group per shape
    entry_patch: np.ndarray  # (m,) patch of each entry
    entry_group: np.ndarray  # (m,) its group (a patch of a grid map: one entry per texel)
    group_shape: np.ndarray  # (G,) index into shape_ids
    group_tri: np.ndarray  # (G,) triangle of a per-triangle map group, else -1
    group_area: np.ndarray  # (G,) area of one side
    tri: np.ndarray  # (t,) the block's triangles
    tri_group: np.ndarray  # (t,) the group of each (of a grid map: the texel most under it)
    # Per shape: the (columns, rows) of its texel grid, None where a map is per triangle (or
    # the block is per shape); group_cell: a grid group's cell, row * columns + column, else -1.
    grids: tuple[tuple[int, int] | None, ...] = ()
    group_cell: np.ndarray | None = None
    entry_weight: np.ndarray | None = None  # (m,) the group's share of the patch (None: 1)
    # (G,) bool: the group is one value for all three channels (a sunsky's part, whose XML
    # scale is a float), or None: every group RGB.
    scalar: np.ndarray | None = None
    # An emitter block's light of each group that is a part of an emitter (``PartLight``,
    # else None), and of the parts of those emitters that are not fitted (held at 1).
    part_lights: tuple = ()
    fixed_parts: tuple = ()
    _matrix: dict = field(default_factory=dict, init=False, repr=False)  # ``matrix`` per n

    @property
    def groups(self) -> int:
        return len(self.group_shape)

    @property
    def label(self) -> str:
        return f"{self.quantity}{'-map' if self.per_patch else ''}"

    def matrix(self, n: int) -> sp.csr_matrix:
        """(n, G) M: the block's patches take M x of the group values x (rows of the other
        patches are 0); a 0/1 partition but for grid maps, whose patches mix texels."""
        if n not in self._matrix:
            w = np.ones(len(self.entry_patch)) if self.entry_weight is None else self.entry_weight
            m = (w, (self.entry_patch, self.entry_group))
            self._matrix[n] = sp.csr_matrix(m, shape=(n, self.groups))
        return self._matrix[n]

    def scatter(self, base: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(n, 3) ``base`` with the group values x (G, 3) put on their patches."""
        out = base.copy()
        out[self.entry_patch] = (self.matrix(len(base)) @ x)[self.entry_patch]
        return out

    def gather(self, patch_values: np.ndarray) -> np.ndarray:
        """(G, C) M^T of (n, C) ``patch_values``: the sum over each group's patches,
        weighted by its share (the adjoint of ``scatter``; C = 3, or 3 per probe)."""
        return np.asarray(self.matrix(patch_values.shape[0]).T @ patch_values)

    def mean(self, patch_values: np.ndarray, patches: Patches) -> np.ndarray:
        """(G, 3) area-weighted mean over each group's patches."""
        w = patches.area[:, None]
        total = self.gather(w)
        return self.gather(patch_values * w) / np.maximum(total, np.finfo(float).tiny)


def apply_blocks(patches: Patches, blocks, values) -> tuple[np.ndarray, np.ndarray]:
    """(E, rho) of ``patches`` with each block's group values (G, 3) put on its patches."""
    E, rho = patches.emission, patches.reflectance
    for b, x in zip(blocks, values, strict=True):
        if b.quantity == "emission":
            E = b.scatter(E, x)
        elif b.quantity == "reflectance":
            rho = b.scatter(rho, x)
    return E, rho


def make_block(
    patches: Patches,
    quantity: str,
    ids,
    *,
    per_patch: bool,
    grids: Mapping[str, tuple[int, int] | None] | None = None,
) -> Block:
    """The block of ``quantity`` over shapes ``ids``, per shape or as a map: per triangle,
    or for the shapes in ``grids`` (id: (columns, rows)) per cell of a texel grid in uv."""
    if quantity not in QUANTITIES:
        raise DiffradError(f"{quantity!r}: choose one of {', '.join(QUANTITIES)}")
    ids = tuple(ids)
    grids = {sid: g for sid, g in (grids or {}).items() if g is not None}
    if grids and not per_patch:
        raise DiffradError(f"{quantity}: a texel grid is for maps, not per-shape values")
    stray = sorted(set(grids) - set(ids))
    if stray:
        raise DiffradError(f"texel grid for {', '.join(stray)}, which is not in the {quantity} map")
    if per_patch and patches.merged:
        raise DiffradError(
            f"--fit {quantity}-map: maps have one value per triangle, and "
            f"{patches.merged_triangles} triangles are merged into patches: pass --patches off"
        )
    tri_param = shape_lookup(patches, ids)[patches.tri_shape]
    tris = np.flatnonzero(tri_param >= 0)
    if patches.merged:  # one entry per patch: its first triangle stands for it
        _, once = np.unique(patches.tri_front[tris], return_index=True)
        tris = tris[np.sort(once)]
    shape_of = tri_param[tris]
    front, back = patches.tri_front[tris], patches.tri_back[tris]
    area = patches.area[front]
    if per_patch:
        # Per triangle, the texel under each of its texture points (-1: a per-triangle group).
        cell = np.full((len(tris), TEXTURE_SAMPLES), -1, dtype=np.int64)
        for k, sid in enumerate(ids):  # (a loop over the mapped shapes, a few)
            if sid in grids:
                mine = shape_of == k
                cell[mine] = _cells(patches, tris[mine], grids[sid], f"{quantity}-map:{sid}")
        # One entry per (triangle, texel under it), weighted by its share of the points.
        pairs, count = np.unique(
            np.stack([np.repeat(np.arange(len(tris)), TEXTURE_SAMPLES), cell.ravel()], axis=1),
            axis=0,
            return_counts=True,
        )
        t, c = pairs[:, 0], pairs[:, 1]
        weight = count / TEXTURE_SAMPLES
        # Groups: a triangle, or a texel of a grid; numbered by their first entry.
        key = np.stack([shape_of[t], c, np.where(c < 0, t, -1)], axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        group_of_pair = rank[inverse.ravel()]
        first = first[order]
        group_shape, group_cell = shape_of[t[first]], c[first]
        group_tri = np.where(group_cell < 0, tris[t[first]], -1)
        # The group most of each triangle lies in (pairs are sorted by triangle).
        most = np.lexsort((-weight, t))
        head = most[np.r_[True, t[most][1:] != t[most][:-1]]]
        group_of_tri = group_of_pair[head]
    else:  # one entry per triangle, in its shape's group
        t = np.arange(len(tris))
        weight = np.ones(len(tris))
        group_of_pair = group_of_tri = shape_of
        group_shape = np.arange(len(ids))
        group_tri = group_cell = np.full(len(ids), -1, dtype=np.int64)
    group_area = np.bincount(group_of_pair, weight * area[t], len(group_shape))
    entry_patch, entry_group, entry_weight = [front[t]], [group_of_pair], [weight]
    if quantity == "reflectance":
        two = back[t] >= 0
        entry_patch.append(back[t][two])
        entry_group.append(group_of_pair[two])
        entry_weight.append(weight[two])
    block = Block(
        quantity,
        ids,
        per_patch,
        np.concatenate(entry_patch).astype(np.int64),
        np.concatenate(entry_group).astype(np.int64),
        group_shape.astype(np.int64),
        group_tri.astype(np.int64),
        group_area,
        tris.astype(np.int64),
        group_of_tri.astype(np.int64),
        tuple(grids.get(sid) for sid in ids),
        group_cell.astype(np.int64),
        # (None where every entry is a whole patch: the partition as before)
        None if np.all(weight == 1.0) else np.concatenate(entry_weight),
    )
    empty = np.bincount(block.group_shape, minlength=len(ids)) == 0
    if np.any(empty):
        raise DiffradError(f"shape(s) {', '.join(np.array(ids)[empty])} have no patches")
    return block


def _cells(patches: Patches, tris: np.ndarray, grid: tuple[int, int], what: str) -> np.ndarray:
    """(t, TEXTURE_SAMPLES) the texel (row * columns + column) of a ``grid`` = (columns,
    rows) bitmap under each texture point of each triangle (``triangle_points``, where
    diffrad's patches average a texture); uv wraps, as a bitmap texture repeats."""
    columns, rows = grid
    if not (columns >= 1 and rows >= 1):
        raise DiffradError(f"{what}@{columns}x{rows}: a texel grid needs at least 1 x 1 cells")
    uv = None if patches.uv is None else patches.uv[patches.faces[tris]]  # (t, 3, 2)
    if uv is None or not np.ptp(uv.reshape(-1, 2), axis=0).all():
        raise DiffradError(
            f"{what}@{columns}x{rows}: the shape has no texture coordinates (uv) that span "
            "both directions, to lay a texel grid on"
        )
    points = np.mod(np.einsum("sk,tkd->tsd", triangle_points(TEXTURE_SAMPLES), uv), 1.0)
    # Mitsuba's bitmap has row 0 at v = 0, and a nearest lookup takes texel floor(u W).
    col = np.minimum((points[..., 0] * columns).astype(np.int64), columns - 1)
    row = np.minimum((points[..., 1] * rows).astype(np.int64), rows - 1)
    return row * columns + col


def smoothness_matrix(patches: Patches, block: Block) -> sp.csr_matrix:
    """(G, G) the Laplacian L of the Dirichlet energy over a map's adjacent triangles (within
    one shape): R(x) = 1/2 sum_c x_c^T L x_c. Zero for a per-shape block."""
    g = block.groups
    i, j, length, dist = adjacency(patches, block)
    if len(i) == 0:
        return sp.csr_matrix((g, g))
    w = length / np.maximum(dist, np.finfo(float).tiny)
    off = sp.coo_matrix((-w, (i, j)), shape=(g, g))
    lap = off + off.T
    return (lap - sp.diags(np.asarray(lap.sum(axis=1)).ravel())).tocsr()


def total_variation(x: np.ndarray, edges, delta: float):
    """(R, dR/dx) of the total variation R = sum_(i,j adjacent) l_ij phi(x_i - x_j) per
    channel, phi(t) = sqrt(t^2 + delta^2) - delta (|t| smoothed within delta, so that
    L-BFGS-B sees a gradient), for x (G, 3) and ``edges`` = (i, j, l) of ``adjacency``."""
    i, j, length = edges
    t = x[i] - x[j]
    root = np.sqrt(t * t + delta * delta)
    value = float(np.sum(length[:, None] * (root - delta)))
    flux = length[:, None] * t / root
    grad = np.zeros_like(x)
    np.add.at(grad, i, flux)
    np.add.at(grad, j, -flux)
    return value, grad


def adjacency(patches: Patches, block: Block):
    """(i, j, shared boundary length, centroid distance) of the adjacent group pairs of a
    map (within one shape; groups adjacent where their triangles share edges); empty for a
    per-shape block."""
    g = block.groups
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    if not block.per_patch or g < 2:
        return empty
    # Adjacency by position, not by vertex index: meshes split their vertices at uv and
    # normal seams (and a fitted.xml PLY gives every triangle its own three).
    v = patches.vertices
    tol = 1e-9 * float(np.ptp(v, axis=0).max() or 1.0)
    _, merged = np.unique(np.round(v / tol), axis=0, return_inverse=True)
    merged = merged.reshape(-1)
    tri_faces = patches.faces[block.tri]
    pairs, edges = trimesh.graph.face_adjacency(faces=merged[tri_faces], return_edges=True)
    if len(pairs) == 0:
        return empty
    gi, gj = block.tri_group[pairs[:, 0]], block.tri_group[pairs[:, 1]]
    keep = (gi != gj) & (block.group_shape[gi] == block.group_shape[gj])
    if not keep.any():
        return empty
    gi, gj, edges = gi[keep], gj[keep], edges[keep]
    first = np.zeros(merged.max() + 1, dtype=np.int64)
    first[merged] = np.arange(len(v))  # a position of each merged vertex
    ends = v[first[edges]]
    length = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    lo, hi = np.minimum(gi, gj), np.maximum(gi, gj)
    key, inverse = np.unique(lo * g + hi, return_inverse=True)
    length = np.bincount(inverse.ravel(), length, len(key))
    i, j = key // g, key % g
    # Group centroids: the area-weighted mean of their triangles' centroids.
    w = patches.area[patches.tri_front[block.tri]]
    c = (
        np.stack(
            [np.bincount(block.tri_group, w * x, g) for x in v[tri_faces].mean(axis=1).T], axis=1
        )
        / np.bincount(block.tri_group, w, g)[:, None]
    )
    dist = np.linalg.norm(c[i] - c[j], axis=1)
    return i.astype(np.int64), j.astype(np.int64), length, dist


# A part's light is traced at the default points per patch, within the pipeline's budget of
# shadow rays per emitter (``_pipeline._policy.light_samples_for``, a layer above).
_PART_RAY_BUDGET = 2**24
_PART_MIN_SAMPLES = 32
# A camera pixel brighter than this many times the brightest radiance of the parts the cameras
# are taken to see (a sunsky's sky) shows another part (the sun's disc, ~5e4 x the sky): a
# sliver of it in one sample of 1024 trips it, and a filter's overshoot (a few %) does not.
SEEN_MAX_FACTOR = 2.0
_SKY_GRID = 512  # directions per half-turn at which that brightest radiance is looked for


@dataclass(frozen=True, eq=False)
class PartLight:
    """One separately scaled part of an emitter's light (a sunsky's sun or sky): the emitter
    (its index in ``patches.lights``), the part's name ``ID.part`` and XML property, its scale
    in the scene, whether the cameras see it, its direct irradiance (n, 3) traced with the
    other parts' scales at 0 (shadow rays and light through specular objects), the shadow
    rays' part of that, and its brightest radiance over all directions."""

    light: int
    name: str
    prop: str
    scale: float
    seen: bool
    irradiance: np.ndarray
    shadow: np.ndarray
    peak: float


def emitter_ids(lights) -> list[str]:
    """The names by which a fit knows the non-area emitters ``lights``: each one's id, or for
    one without an id (Mitsuba's ''), its XML type (``envmap``) where it is the scene's only
    emitter of that type without an id and no emitter has that id ('' otherwise: it cannot
    be named). Scenes as users bring them (the living room's envmap) often name none."""
    own = [e.id() for e in lights]
    kinds = [None if i else classify(e).kind.plugin for e, i in zip(lights, own, strict=True)]
    return [i or (k if k and kinds.count(k) == 1 and k not in own else "")
            for i, k in zip(own, kinds, strict=True)]  # fmt: skip


def part_names(lights) -> dict[str, tuple[int, int]]:
    """``ID.part`` -> (index in ``lights``, index in its kind's ``parts``) for the named
    emitters whose light has separately scaled parts (a sunsky: ``ID.sun``, ``ID.sky``)."""
    names = emitter_ids(lights)
    return {f"{eid}.{part[0]}": (i, k) for i, (e, eid) in enumerate(zip(lights, names, strict=True))
            if eid for k, part in enumerate(classify(e).kind.parts)}  # fmt: skip


def emitter_block(patches: Patches, ids, area: Mapping[str, str] | None = None, *,
                  cameras=()) -> Block:  # fmt: skip
    """The strengths of emitters by id, one group each: a factor on the emitter's radiance
    as the scene gives it (1 = as given). An area emitter (``area``: its id -> its shape's)
    scales the emission of its shape's front patches, its group's entries; the others
    (``patches.lights``: point, spot, directional, constant, envmap) their direct light
    (``light_parts``), RGB. An emitter whose light has parts (a sunsky) is fitted by them,
    ``ID.sun`` and ``ID.sky``, one scalar each (its id alone: all of them), each part's light
    traced with the others off; ``cameras`` (``CameraWeights``) must not show a part the
    cameras are not taken to see (the sun's disc)."""
    ids, area = tuple(ids), dict(area or {})
    names = emitter_ids(patches.lights)
    parts = part_names(patches.lights)
    known = [i for i in names if i] + list(area)
    wanted = []
    for eid in ids:
        if eid in known and eid in names:  # a sunsky by its id: all its parts
            own = [p for p, (i, _) in parts.items() if i == names.index(eid)]
            wanted += own or [eid]
        elif eid in known or eid in parts:
            wanted.append(eid)
        else:
            raise DiffradError(
                f"--fit emitter:{eid}: no such emitter; the scene's emitters with an id: "
                f"{', '.join(known + list(parts)) or 'none'}"
            )
    if len(set(wanted)) != len(wanted):
        raise DiffradError(f"emitter ids repeated: {', '.join(ids)}")
    ids, k = tuple(wanted), len(wanted)
    shapes = [area.get(eid) for eid in ids]
    lookup = shape_lookup(patches, [s for s in shapes if s is not None])
    of_shape = lookup[patches.shape]
    front = (patches.patch_side > 0) & (of_shape >= 0)
    group = np.array([g for g, s in enumerate(shapes) if s is not None], dtype=np.int64)
    entry, none = np.flatnonzero(front), np.zeros(0, np.int64)
    is_part = [eid in parts and eid not in known for eid in ids]
    touched = sorted({parts[e][0] for e, p in zip(ids, is_part, strict=True) if p})
    traced = {i: _trace_parts(patches, i, names[i]) for i in touched}
    lit = tuple(traced[parts[e][0]][parts[e][1]] if p else None
                for e, p in zip(ids, is_part, strict=True))  # fmt: skip
    for p in lit:
        if p is not None and p.scale == 0:
            raise DiffradError(f"--fit emitter:{p.name}: its {p.prop} is 0 in the scene, so a "
                               "factor on it changes nothing")  # fmt: skip
    fixed = tuple(p for ps in traced.values() for p in ps if all(p is not q for q in lit))
    block = Block("emitter", ids, False, entry, group[of_shape[entry]], np.arange(k),
                  np.full(k, -1), np.zeros(k), none, none,
                  scalar=np.array(is_part, dtype=bool) if any(is_part) else None,
                  part_lights=lit, fixed_parts=fixed)  # fmt: skip
    light_parts(patches, block)  # (its checks: one environment where one is fitted)
    for i, ps in traced.items():
        _check_unseen(ps, cameras, names[i])
    return block


def _trace_parts(patches: Patches, i: int, name: str) -> list[PartLight]:
    """Each part of ``patches.lights[i]``'s light alone: its scale kept, the others' set to 0
    (Mitsuba's own parameters, restored after), traced as the solve traces any emitter."""
    import mitsuba as mi

    emitter = patches.lights[i]
    kind = classify(emitter).kind
    params = mi.traverse(emitter)
    scales = {prop: float(params[prop]) for _, prop, _ in kind.parts}
    samples = max(_PART_MIN_SAMPLES, min(DEFAULT_LIGHT_SAMPLES, _PART_RAY_BUDGET // patches.n))
    alone = patches.with_sources(lights=(emitter,), irradiance=None, light_irradiance=None,
                                 sky_guide=None)  # fmt: skip
    out = []
    try:
        for part, prop, seen in kind.parts:
            for _, other, _ in kind.parts:
                params[other] = scales[other] if other == prop else 0.0
            params.update()
            traced = compute_direct_light(alone, samples=samples, show_progress=False)
            out.append(PartLight(i, f"{name}.{part}", prop, scales[prop], seen,
                                 traced.irradiance, traced.light_irradiance[0],
                                 _peak_radiance(emitter)))  # fmt: skip
    finally:
        for prop, value in scales.items():
            params[prop] = value
        params.update()
    return out


def _peak_radiance(emitter) -> float:
    """The largest channel of the emitter's radiance over a 2 _SKY_GRID x _SKY_GRID grid of
    directions (cell centres)."""
    import drjit as dr
    import mitsuba as mi

    u, v = np.meshgrid((np.arange(2 * _SKY_GRID) + 0.5) / (2 * _SKY_GRID),
                       (np.arange(_SKY_GRID) + 0.5) / _SKY_GRID)  # fmt: skip
    phi, theta = 2 * np.pi * u.ravel(), np.pi * v.ravel()
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    si = dr.zeros(mi.SurfaceInteraction3f, d.shape[1])
    si.wi = -mi.Vector3f(d.astype(np.float32))
    return float(np.max(np.array(emitter.eval(si))))


def _check_unseen(parts: list[PartLight], cameras, name: str) -> None:
    """Refuse cameras whose view of the environment shows a part they are not taken to see:
    a pixel brighter than SEEN_MAX_FACTOR x the seen parts' brightest radiance."""
    if all(p.seen for p in parts):
        return
    limit = SEEN_MAX_FACTOR * sum(p.peak for p in parts if p.seen)  # (peaks at scene scales)
    for k, cam in enumerate(cameras):
        bg = getattr(cam, "background", None)
        if bg is not None and np.max(bg) > limit:
            row, col = np.unravel_index(int(np.argmax(bg.max(axis=-1))), bg.shape[:2])
            hidden = ", ".join(p.name for p in parts if not p.seen)
            raise DiffradError(
                f"--fit emitter:{name}: sensor {k} sees {hidden} (pixel row {row}, column "
                f"{col}: brighter than {SEEN_MAX_FACTOR:g} x the brightest sky), whose view "
                "the fit cannot scale apart from the sky's: fit views that do not show it"
            )


def light_parts(patches: Patches, block: Block) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H_l (k, n, 3) the direct irradiance of each of the block's non-area emitters (0 for an
    area one), the rest of H, (k,) bool: the group scales the sky the cameras see: the
    scene's one environment, or the part of it they see). H_l is the shadow-ray part traced
    for emitter l (the light that reached the patches through specular objects is the
    environment's, where there is one), or a part's own light traced alone; an emitter fitted
    by parts leaves its own light out of the rest, and its parts not fitted in it."""
    n, ids = patches.n, emitter_ids(patches.lights)
    lit = block.part_lights or (None,) * block.groups
    index = [p.light if p is not None else (ids.index(i) if i in ids else -1)
             for i, p in zip(block.shape_ids, lit, strict=True)]  # fmt: skip
    H = np.zeros((n, 3)) if patches.irradiance is None else patches.irradiance
    shadow = patches.light_irradiance
    if shadow is None:
        shadow = np.zeros((len(patches.lights), n, 3))
    parts = np.zeros((len(index), n, 3))
    for k, (i, p) in enumerate(zip(index, lit, strict=True)):
        if p is not None:
            parts[k] = p.irradiance
        elif i >= 0:
            parts[k] = shadow[i]
    envs = environments(patches.lights)
    one = len(envs) == 1
    whole = np.array([p is None and one and i == envs[0] for i, p in zip(index, lit, strict=True)],
                     dtype=bool)  # fmt: skip
    sky = whole | np.array([p is not None and p.seen and one and i == envs[0]
                            for i, p in zip(index, lit, strict=True)], dtype=bool)  # fmt: skip
    through = H - shadow.sum(axis=0)  # the light through specular objects: the sky's
    parts[whole] += through
    fitted_env = [i for i in index if i in envs]
    if fitted_env and len(envs) > 1:
        raise DiffradError(
            f"--fit emitter:{ids[fitted_env[0]]}: the scene has "
            f"{len(envs)} environment emitters, whose sky the cameras see summed: fit one "
            "environment's strength where it is the only one"
        )
    own = np.array([p is None for p in lit], dtype=bool)  # (a part's light is not in H)
    rest = H - parts[own].sum(axis=0)
    for i in {p.light for p in lit if p is not None}:
        rest = rest - shadow[i] - (through if one and i == envs[0] else 0.0)
    for p in block.fixed_parts:
        rest = rest + p.irradiance
    return parts, rest, sky


def scale_lights(patches: Patches, block: Block, x: np.ndarray) -> Patches:
    """``patches`` with the block's emitters scaled by their strengths x (k, 3): an area
    emitter's emission, the others' direct light (an emitter fitted by parts: the sum of
    its parts' at their strengths, those not fitted at 1)."""
    parts, rest, _ = light_parts(patches, block)
    ids = emitter_ids(patches.lights)
    lit = block.part_lights or (None,) * block.groups
    whole = [k for k, (i, p) in enumerate(zip(block.shape_ids, lit, strict=True))
             if p is None and i in ids]  # fmt: skip
    shadow = None if patches.light_irradiance is None else patches.light_irradiance.copy()
    if shadow is not None:
        shadow[[ids.index(block.shape_ids[k]) for k in whole]] *= x[whole][:, None, :]
        for i in {p.light for p in lit if p is not None}:
            shadow[i] = sum(x[k] * p.shadow for k, p in enumerate(lit)
                            if p is not None and p.light == i)  # fmt: skip
            shadow[i] += sum((p.shadow for p in block.fixed_parts if p.light == i), 0.0)
    E = patches.emission.copy()
    E[block.entry_patch] *= x[block.entry_group]
    H = rest + np.einsum("knc,kc->nc", parts, x)
    return replace(patches, emission=E, irradiance=None if patches.irradiance is None else H,
                   light_irradiance=shadow)  # fmt: skip
