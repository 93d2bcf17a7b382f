"""Images and meshes on disk: linear EXR (OpenEXR), sRGB PNG previews, PLY patch meshes."""

from __future__ import annotations

import os

import numpy as np

from ._atomic import atomic_file
from ._errors import DiffradError


def write_exr(path: str, rgb: np.ndarray) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with (
        OpenEXR.File(header, {"RGB": np.ascontiguousarray(rgb, dtype=np.float32)}) as f,
        atomic_file(path) as tmp,
    ):
        f.write(tmp)


def read_exr(path: str) -> np.ndarray:
    """(H, W, 3) float32 RGB; a one-channel image is broadcast to grey."""
    import OpenEXR

    if not os.path.isfile(path):
        raise DiffradError(f"{path}: no such image")
    try:
        with OpenEXR.File(path) as f:
            channels = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as exc:
        raise DiffradError(f"{path}: not a readable OpenEXR image ({exc})") from None
    for key in ("RGB", "RGBA"):
        if key in channels:
            return channels[key][..., :3].astype(np.float32)
    if all(c in channels for c in "RGB"):
        return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float32)
    if len(channels) == 1:
        (only,) = channels.values()
        if only.ndim == 2:
            return np.repeat(only[..., None], 3, axis=-1).astype(np.float32)
    raise DiffradError(f"{path}: no R, G, B channels (found {', '.join(sorted(channels))})")


def to_srgb8(rgb: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear RGB to 8-bit sRGB (clipped), the usual display transform."""
    x = np.clip(np.nan_to_num(rgb * exposure), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def write_png(path: str, rgb: np.ndarray, exposure: float = 1.0) -> None:
    from PIL import Image

    with atomic_file(path) as tmp:
        Image.fromarray(to_srgb8(rgb, exposure)).save(tmp)


def write_ply(path: str, patches, radiosity: np.ndarray) -> None:
    """Patch mesh with per-face radiosity, emission, reflectance and shape index (float PLY).

    A two-sided shape contributes one face per side; back faces wind the other way. A merged
    patch is all of its triangles, each with the patch's values.
    """
    import trimesh

    patch, tri = patches.members()
    faces = patches.faces[tri]
    back = patches.patch_side[patch] < 0
    faces[back] = faces[back][:, ::-1]
    mesh = trimesh.Trimesh(patches.vertices, faces, process=False)
    attrs = {"shape": patches.shape[patch].astype(np.float32)}
    for name, value in (
        ("radiosity", radiosity),
        ("emission", patches.emission),
        ("reflectance", patches.reflectance),
    ):
        for c, channel in enumerate("rgb"):
            attrs[f"{name}_{channel}"] = value[patch, c].astype(np.float32)
    mesh.face_attributes.update(attrs)
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write(trimesh.exchange.ply.export_ply(mesh, include_attributes=True))
