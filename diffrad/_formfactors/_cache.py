"""Saved solutions and the form-factor cache.

A solution directory holds ``solution.npz`` (the patches and B), so new views only re-render
(``diffrad render``). Form factors depend on geometry alone: they are cached under a key made
from the patch geometry and the method's settings, so a run that changes only emission or
reflectance re-solves without recomputing them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from ._compute import FormFactors

SOLUTION_FILE = "solution.npz"
_FORMAT = 2  # 2: specular object ids


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffrad", "form-factors")


def _saved_fields():
    """Patches fields stored in a solution: all but the specular objects, which hold Mitsuba
    BSDFs and are re-read from the scene file (``diffrad render`` loads it anyway)."""
    return [f for f in dataclasses.fields(Patches) if f.name != "specular"]


def save_solution(path: str, patches: Patches, radiosity: np.ndarray, *, scene_path: str) -> None:
    arrays = {f.name: getattr(patches, f.name) for f in _saved_fields()}
    arrays["shape_ids"] = np.array(json.dumps(list(patches.shape_ids)))  # no pickled objects
    arrays["specular_ids"] = np.array(json.dumps([s.id for s in patches.specular]))
    np.savez_compressed(
        path,
        radiosity=radiosity,
        scene_path=np.array(os.path.abspath(scene_path)),
        format=np.array(_FORMAT),
        **arrays,
    )


def load_solution(directory: str) -> tuple[Patches, np.ndarray, str]:
    """(patches, radiosity, scene path) of a ``diffrad solve`` output directory."""
    path = os.path.join(directory, SOLUTION_FILE) if os.path.isdir(directory) else directory
    if not os.path.isfile(path):
        raise DiffradError(f"{directory}: no {SOLUTION_FILE} (run diffrad solve --out DIR first)")
    try:
        with np.load(path, allow_pickle=False) as data:
            if int(data["format"]) != _FORMAT:
                raise DiffradError(f"{path}: solution format {int(data['format'])} unsupported")
            fields = {}
            for f in _saved_fields():
                value = data[f.name]
                fields[f.name] = value.item() if value.ndim == 0 else value
            fields["shape_ids"] = tuple(json.loads(str(data["shape_ids"])))
            specular_ids = json.loads(str(data["specular_ids"]))
            radiosity = data["radiosity"]
            scene_path = str(data["scene_path"])
    except (KeyError, ValueError, OSError) as exc:
        raise DiffradError(f"{path}: not a diffrad solution ({exc})") from None
    fields["dropped_degenerate"] = int(fields["dropped_degenerate"])
    fields["max_edge"] = float(fields["max_edge"])
    if specular_ids:  # Mitsuba BSDFs are not stored: take them from the scene file again
        from .._scene._load import load_scene

        if not os.path.isfile(scene_path):
            raise DiffradError(
                f"{path}: its specular objects come from {scene_path}, which is gone"
            )
        specular = load_scene(scene_path).specular
        if [s.id for s in specular] != specular_ids:
            raise DiffradError(f"{scene_path}: its specular objects changed since the solve")
        fields["specular"] = specular
    return Patches(**fields), radiosity, scene_path


def geometry_key(patches: Patches, method: str, options: dict) -> str:
    """Hash of everything form factors depend on: geometry, sidedness and method settings."""
    h = hashlib.sha256()
    for array in (patches.vertices, patches.faces, patches.tri_front, patches.tri_back,
                  patches.patch_tri, patches.patch_side):  # fmt: skip
        h.update(np.ascontiguousarray(array).tobytes())
        h.update(str(array.shape).encode())
    for shape in patches.specular:  # specular objects occlude or redirect rays
        for array in (shape.vertices, shape.faces, shape.to_world, shape.normals):
            if array is not None:
                h.update(np.ascontiguousarray(array).tobytes())
        h.update(f"{shape.kind} {shape.flip_normals} {shape.bsdf}".encode())  # BSDF parameters
    h.update(json.dumps({"method": method, **options, "format": _FORMAT}, sort_keys=True).encode())
    return h.hexdigest()[:32]


def load_cached(cache_dir: str, key: str) -> FormFactors | None:
    path = os.path.join(cache_dir, f"{key}.npz")
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return FormFactors(
                n=int(data["n"]),
                indptr=data["indptr"],
                indices=data["indices"],
                values=data["values"],
                method=str(data["method"]),
                options=json.loads(str(data["options"])),
            )
    except (KeyError, ValueError, OSError):
        return None  # a damaged cache entry is recomputed, not trusted


def store_cached(cache_dir: str, key: str, ff: FormFactors) -> None:
    os.makedirs(cache_dir, exist_ok=True)
    tmp = os.path.join(cache_dir, f".{key}.{os.getpid()}.npz")
    np.savez(
        tmp,
        n=np.array(ff.n),
        indptr=ff.indptr,
        indices=ff.indices,
        values=ff.values,
        method=np.array(ff.method),
        options=np.array(json.dumps(ff.options)),
    )
    os.replace(tmp, os.path.join(cache_dir, f"{key}.npz"))  # atomic: no half-written entry
