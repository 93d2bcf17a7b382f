"""Saved solutions: ``solution.npz`` holds the patches and B, so new views only re-render
(``diffrad render``) without solving."""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
import zlib

import numpy as np

from .._core._atomic import atomic_file
from .._core._errors import DiffradError
from .._patches._mesh import Patches, glossy_of, texture_kinds, textures_of
from .._patches._sources import Sources
from .._scene._load import load_scene

SOLUTION_FILE = "solution.npz"
# 2: specular object ids. (Optional fields added since load as None: a solution saved before
# ``vertex_normals`` renders its meshes flat.)
_FORMAT = 2
# Mitsuba objects are not stored: specular objects (their BSDFs), non-area emitters and the
# textured shapes' BSDFs and emitters are re-read from the scene file (``diffrad render``
# loads it anyway).
_MITSUBA_FIELDS = ("specular", "glossy", "textures", "mitsuba_owner")
# The arrays of ``Patches.sources``, stored under their own names beside the mesh's (its
# ``lights`` are Mitsuba objects, re-read as above).
_SOURCE_ARRAYS = ("emission", "irradiance", "light_irradiance", "sky_guide")


_JSON_FIELDS = ("shape_ids", "skipped")
_EXTRA = "extra_"


def _tuples(value):
    """JSON lists back to the tuples they were."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _saved_fields():
    """Patches fields stored in a solution: all but the Mitsuba objects and the sources."""
    skip = (*_MITSUBA_FIELDS, "sources")
    return [f for f in dataclasses.fields(Patches) if f.name not in skip]


def save_solution(
    path: str,
    patches: Patches,
    radiosity: np.ndarray,
    *,
    scene_path: str,
    approximate_bsdf: bool = False,
    extras: dict | None = None,
) -> None:
    """Write ``solution.npz``; ``approximate_bsdf`` is how the scene was loaded, so that its
    specular objects, split BSDFs and emitters are re-read the same way; ``extras``, per-patch
    arrays stored beside B under ``extra_<name>`` (``load_extras``)."""
    arrays = {f.name: getattr(patches, f.name) for f in _saved_fields()}
    arrays |= {name: getattr(patches.sources, name) for name in _SOURCE_ARRAYS}
    arrays = {k: v for k, v in arrays.items() if v is not None}  # optional fields: absent
    for name, value in (extras or {}).items():
        if value is not None:
            arrays[f"{_EXTRA}{name}"] = np.asarray(value)
    for name in _JSON_FIELDS:  # tuples of strings as JSON: no pickled objects
        arrays[name] = np.array(json.dumps(getattr(patches, name)))
    arrays["specular_ids"] = np.array(json.dumps([s.id for s in patches.specular]))
    arrays["lights"] = np.array(len(patches.lights))
    arrays["glossy"] = np.array(json.dumps([k for k, _ in patches.glossy]))
    arrays["textures"] = np.array(json.dumps(texture_kinds(patches)))
    arrays["approximate_bsdf"] = np.array(bool(approximate_bsdf))
    with atomic_file(path) as tmp:  # (the temporary keeps the .npz that savez would add)
        _savez(tmp, radiosity, scene_path, arrays)


def _savez(path: str, radiosity: np.ndarray, scene_path: str, arrays: dict) -> None:
    np.savez_compressed(
        path,
        radiosity=radiosity,
        scene_path=np.array(os.path.abspath(scene_path)),
        format=np.array(_FORMAT),
        **arrays,
    )


def load_extras(directory: str) -> dict:
    """The ``extras`` a solution was saved with ({} if none); call after ``load_solution``,
    which checks the file."""
    path = os.path.join(directory, SOLUTION_FILE) if os.path.isdir(directory) else directory
    with np.load(path, allow_pickle=False) as data:
        return {k[len(_EXTRA) :]: data[k] for k in data.files if k.startswith(_EXTRA)}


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
                if f.name not in data and f.default is not dataclasses.MISSING:
                    continue  # an optional field that was not set (or saved before it existed)
                value = data[f.name]
                if f.name in _JSON_FIELDS:
                    fields[f.name] = _tuples(json.loads(str(value)))
                else:
                    fields[f.name] = value.item() if value.ndim == 0 else value
            # E is required, the traced light optional.
            sources = {k: data[k] for k in _SOURCE_ARRAYS if k == "emission" or k in data}
            specular_ids = json.loads(str(data["specular_ids"]))
            lights = int(data["lights"]) if "lights" in data else 0
            glossy = json.loads(str(data["glossy"])) if "glossy" in data else []
            textures = json.loads(str(data["textures"])) if "textures" in data else []
            approximate = bool(data["approximate_bsdf"]) if "approximate_bsdf" in data else False
            radiosity = data["radiosity"]
            scene_path = str(data["scene_path"])
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        # (a truncated or damaged file: an interrupted write of an older version, a copy)
        raise DiffradError(f"{path}: not a readable diffrad solution ({exc})") from None
    fields["dropped_degenerate"] = int(fields["dropped_degenerate"])
    fields["max_edge"] = float(fields["max_edge"])
    if specular_ids or lights or glossy or textures:  # Mitsuba objects: from the scene again
        if not os.path.isfile(scene_path):
            raise DiffradError(
                f"{path}: its specular objects and emitters come from {scene_path}, which is gone"
            )
        scene = load_scene(scene_path, approximate_bsdf=approximate)
        changed = [s.id for s in scene.specular] != specular_ids or len(scene.lights) != lights
        if changed or [k for k, _ in glossy_of(scene)] != glossy:
            raise DiffradError(
                f"{scene_path}: its specular objects or emitters changed since the solve"
            )
        fields["specular"], sources["lights"] = scene.specular, scene.lights
        fields["glossy"] = glossy_of(scene)
        fields["textures"] = textures_of(scene, textures)
        fields["mitsuba_owner"] = scene.mi_scene  # the objects above die with it
    return Patches(**fields, sources=Sources(**sources)), radiosity, scene_path
