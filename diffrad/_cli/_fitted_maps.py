"""A map fit's files: per mapped shape the map as a bitmap texture (what fitted.xml's texture
reads, so Mitsuba's path tracer renders the fitted scene directly), and a picture of the map
and of its uncertainty. A per-triangle map is a bitmap of one texel per triangle on a PLY
mesh of the shape's triangles; a grid map (``ID@WxH``) is the W x H bitmap itself, on the
shape's own uv (unless the shape also has a per-triangle map, whose mesh it then shares).

    DIR/maps/ID.ply                        the shape's triangles, uv at their texels
    DIR/maps/ID.QUANTITY.exr               the map (emission: radiance L = E / pi)
    DIR/maps/ID.QUANTITY.png               the map's luminance over the shape, plotted
    DIR/maps/ID.QUANTITY.sigma.{exr,png}   its conditional 1-sigma error (same units)
"""

from __future__ import annotations

import math
import os

import mitsuba as mi
import numpy as np
from scipy import ndimage

from .._core import _imageio as io
from .._inverse._problem import FitResult
from .._patches._mesh import Patches
from ._fitted_xml import FittedScene

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 Y of linear RGB
TEXEL_FILL = 0.25  # half-size of a triangle's uv footprint inside its texel, in texels


def atlas_shape(count: int) -> tuple[int, int]:
    """(height, width) of a near-square atlas with ``count`` texels."""
    w = max(1, math.ceil(math.sqrt(count)))
    return max(1, math.ceil(count / w)), w


def atlas_image(values: np.ndarray) -> np.ndarray:
    """(H, W, 3): texel t = row t // W, column t % W holds values[t]."""
    h, w = atlas_shape(len(values))
    img = np.zeros((h * w, 3))
    img[: len(values)] = values
    return img.reshape(h, w, 3)


def grid_image(values: np.ndarray, cells: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(rows, columns, 3): each occupied cell's value; a cell under no texture point of any
    triangle takes its nearest occupied cell's (no patch reads it, but a bitmap holds one)."""
    columns, rows = grid
    img = np.zeros((rows * columns, 3))
    img[cells] = values
    empty = np.ones(rows * columns, dtype=bool)
    empty[cells] = False
    if empty.any():
        near = ndimage.distance_transform_edt(
            empty.reshape(rows, columns), return_distances=False, return_indices=True
        )
        img = img.reshape(rows, columns, 3)[near[0], near[1]].reshape(-1, 3)
    return img.reshape(rows, columns, 3)


def write_mesh(path: str, patches: Patches, tris: np.ndarray) -> None:
    """The triangles ``tris`` as a PLY mesh, three vertices of their own each, with uvs in
    a small triangle at the centre of their texel (``atlas_shape``)."""
    h, w = atlas_shape(len(tris))
    k = np.arange(len(tris))
    cu, cv = (k % w + 0.5) / w, (k // w + 0.5) / h
    du, dv = TEXEL_FILL / w, TEXEL_FILL / h
    # Mitsuba's bitmap has row 0 at v = 0 (and its PLY reader keeps v as written).
    uv = np.stack(
        [
            np.stack([cu - du, cv - dv], 1),
            np.stack([cu + du, cv - dv], 1),
            np.stack([cu - du, cv + dv], 1),
        ],
        axis=1,
    ).reshape(-1, 2)
    positions = patches.vertices[patches.faces[tris]].reshape(-1, 3)
    mesh = mi.Mesh("map", len(positions), len(tris), has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.ravel().astype(np.float32))
    params["faces"] = mi.UInt32(np.arange(3 * len(tris), dtype=np.uint32))
    params["vertex_texcoords"] = mi.Float(uv.ravel().astype(np.float32))
    params.update()
    mesh.write_ply(path)


def _plot(path: str, patches: Patches, tris: np.ndarray, values, title: str, unit: str):
    """Luminance of per-triangle ``values`` over the shape, projected on its best-fit plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    v = patches.vertices[patches.faces[tris]].reshape(-1, 3)
    centre = v.mean(axis=0)
    _, _, axes = np.linalg.svd(v - centre, full_matrices=False)
    xy = (v - centre) @ axes[:2].T
    # The principal axes of a square are any two: turn the plot to the smallest bounding box
    # (1-degree steps), so that a rectangle's sides run along x and y.
    hull = xy[np.unique(np.round(xy, 9), axis=0, return_index=True)[1]]
    turns = np.deg2rad(np.arange(90.0))
    c, s_ = np.cos(turns), np.sin(turns)
    x = hull[:, :1] * c - hull[:, 1:] * s_  # (points, angles)
    y = hull[:, :1] * s_ + hull[:, 1:] * c
    a = turns[np.argmin(np.ptp(x, axis=0) * np.ptp(y, axis=0))]
    xy = xy @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    tri = Triangulation(xy[:, 0], xy[:, 1], np.arange(len(v)).reshape(-1, 3))
    fig, ax = plt.subplots(figsize=(6, 5))
    art = ax.tripcolor(tri, facecolors=values @ LUMINANCE, cmap="inferno", shading="flat")
    fig.colorbar(art, ax=ax, label=unit)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("m (in the shape's plane of best fit)")
    ax.set_ylabel("m")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def map_files(out: str, emission_maps, reflectance_maps) -> list[str]:
    """The paths ``write_maps`` will write for these mapped shapes (the overwrite check)."""
    paths = []
    for quantity, ids in (("emission", emission_maps), ("reflectance", reflectance_maps)):
        for sid in ids:
            stem = os.path.join(out, "maps", f"{sid}.{quantity}")
            paths += [os.path.join(out, "maps", f"{sid}.ply"), f"{stem}.exr", f"{stem}.png"]
            paths += [f"{stem}.sigma.exr", f"{stem}.sigma.png"]
    return list(dict.fromkeys(paths))


def write_maps(out: str, patches: Patches, result: FitResult, xml: FittedScene) -> dict:
    """Write every map's files and point ``xml``'s shapes at them; returns {name: path}."""
    folder = os.path.join(out, "maps")
    os.makedirs(folder, exist_ok=True)
    # Shapes with a per-triangle map get a mesh of their own; their grid maps go on it too.
    per_triangle = {
        sid
        for b in result.blocks
        if b.per_patch
        for sid, grid in zip(b.shape_ids, b.grids, strict=True)
        if grid is None
    }
    written, meshes = {}, set()
    for b, x, sigma in zip(result.blocks, result.values, result.uncertainty, strict=True):
        if not b.per_patch:
            continue
        for k, (sid, grid) in enumerate(zip(b.shape_ids, b.grids, strict=True)):
            mine = b.group_shape[b.tri_group] == k
            tris, tri_group = b.tri[mine], b.tri_group[mine]
            emission = b.quantity == "emission"
            scale = 1.0 / math.pi if emission else 1.0  # the XML's radiance L = E / pi
            # Each triangle's value (a grid map's patches mix the texels under them).
            per_tri = b.scatter(np.zeros((patches.n, 3)), x)[patches.tri_front[tris]]
            if sid in per_triangle:
                mesh = os.path.join(folder, f"{sid}.ply")
                if sid not in meshes:  # emission and reflectance maps of one shape share it
                    write_mesh(mesh, patches, tris)
                    xml.set_mesh(sid, os.path.join("maps", f"{sid}.ply"))
                    meshes.add(sid)
                    written[f"{sid}.mesh"] = mesh
                image = atlas_image(per_tri * scale)
                image_sigma = atlas_image(sigma[tri_group] * scale)
            else:
                g = np.flatnonzero(b.group_shape == k)
                image = grid_image(x[g] * scale, b.group_cell[g], grid)
                image_sigma = grid_image(sigma[g] * scale, b.group_cell[g], grid)
            stem = os.path.join(folder, f"{sid}.{b.quantity}")
            io.write_exr(f"{stem}.exr", image.astype(np.float32))
            io.write_exr(f"{stem}.sigma.exr", image_sigma.astype(np.float32))
            unit = "radiance L (W/m²/sr)" if emission else "reflectance"
            _plot(f"{stem}.png", patches, tris, per_tri * scale, f"{sid}: fitted {b.quantity}",
                  unit)  # fmt: skip
            seen = np.where(np.isfinite(sigma[tri_group]), sigma[tri_group], np.nan) * scale
            _plot(f"{stem}.sigma.png", patches, tris, seen,  # (unseen: blank)
                  f"{sid}: conditional 1-sigma of the {b.quantity}", unit)  # fmt: skip
            rel = os.path.join("maps", f"{sid}.{b.quantity}.exr")
            if emission:
                xml.set_emission(sid, texture=rel)
            else:
                xml.set_reflectance(sid, texture=rel)
            written[f"{sid}.{b.quantity}"] = f"{stem}.exr"
            written[f"{sid}.{b.quantity}.png"] = f"{stem}.png"
            written[f"{sid}.{b.quantity}.sigma"] = f"{stem}.sigma.exr"
            written[f"{sid}.{b.quantity}.sigma.png"] = f"{stem}.sigma.png"
    return written
