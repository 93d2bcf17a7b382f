"""The form-factor cache. Form factors depend on geometry alone: they are cached under a key
made from the patch geometry and the method's settings, so a run that changes only emission
or reflectance re-solves without recomputing them."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from .._patches._mesh import Patches
from ._hierarchy import LinkedFormFactors
from ._matrix import FormFactors
from ._specular import COATING_BOUNCES

# Part of every key: 2 since specular objects joined the geometry, 3 since coloured F and
# split BSDFs' coatings, 4 since coatings shade with vertex normals and split patches'
# rays weigh their lobe's g(mu), 6 since buried rays drop out (solids: exposed_share) and
# rays that reach a split patch weigh its g(mu_o).
_FORMAT = 6


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffrad", "form-factors")


def geometry_key(patches: Patches, method: str, options: dict) -> str:
    """Hash of everything form factors depend on: geometry, sidedness and method settings."""
    h = hashlib.sha256()
    for array in (patches.vertices, patches.faces, patches.tri_front, patches.tri_back,
                  patches.patch_tri, patches.patch_side):  # fmt: skip
        h.update(np.ascontiguousarray(array).tobytes())
        h.update(str(array.shape).encode())
    if patches.merged:  # which triangles make each patch (absent: one each, keys as before)
        for array in (patches.patch_tris, patches.patch_start):
            h.update(np.ascontiguousarray(array).tobytes())
            h.update(str(array.shape).encode())
    for shape in patches.specular:  # specular objects occlude or redirect rays
        for array in (shape.vertices, shape.faces, shape.to_world, shape.normals, shape.uv):
            if array is not None:
                h.update(np.ascontiguousarray(array).tobytes())
        h.update(f"{shape.kind} {shape.flip_normals} {shape.bsdf}".encode())  # BSDF parameters
    for index, bsdf in patches.glossy:  # split BSDFs' coatings reflect rays on
        h.update(f"glossy {index} {bsdf} {COATING_BOUNCES}".encode())
    if patches.glossy and patches.vertex_normals is not None:  # the coatings' shading
        h.update(np.ascontiguousarray(patches.vertex_normals).tobytes())
    if patches.solid is not None:  # which triangles bury points (it depends on the lights)
        h.update(np.ascontiguousarray(patches.solid[patches.tri_shape]).tobytes())
    h.update(json.dumps({"method": method, **options, "format": _FORMAT}, sort_keys=True).encode())
    return h.hexdigest()[:32]


def load_cached(cache_dir: str, key: str) -> FormFactors | None:
    path = os.path.join(cache_dir, f"{key}.npz")
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if "recv" in data:  # hierarchical links
                return LinkedFormFactors(
                    n=int(data["n"]),
                    parent=data["parent"],
                    sizes=tuple(int(s) for s in data["sizes"]),
                    node_area=data["node_area"],
                    recv=data["recv"],
                    send=data["send"],
                    values=data["values"],
                    method=str(data["method"]),
                    options=json.loads(str(data["options"])),
                    info=json.loads(str(data["info"])),
                )
            return FormFactors(
                n=int(data["n"]),
                indptr=data["indptr"],
                indices=data["indices"],
                values=data["values"],
                method=str(data["method"]),
                options=json.loads(str(data["options"])),
                exposed_share=data["exposed_share"] if "exposed_share" in data else None,
            )
    except (KeyError, ValueError, OSError):
        return None  # a damaged cache entry is recomputed, not trusted


def store_cached(cache_dir: str, key: str, ff: FormFactors | LinkedFormFactors) -> None:
    os.makedirs(cache_dir, exist_ok=True)
    tmp = os.path.join(cache_dir, f".{key}.{os.getpid()}.npz")
    if isinstance(ff, LinkedFormFactors):
        arrays = {
            "parent": ff.parent,
            "sizes": np.array(ff.sizes),
            "node_area": ff.node_area,
            "recv": ff.recv,
            "send": ff.send,
            "info": np.array(json.dumps(ff.info)),
        }
    else:
        arrays = {"indptr": ff.indptr, "indices": ff.indices}
        if ff.exposed_share is not None:
            arrays["exposed_share"] = ff.exposed_share
    np.savez(
        tmp,
        n=np.array(ff.n),
        values=ff.values,
        method=np.array(ff.method),
        options=np.array(json.dumps(ff.options)),
        **arrays,
    )
    os.replace(tmp, os.path.join(cache_dir, f"{key}.npz"))  # atomic: no half-written entry
