"""A walkthrough's cameras: a list of views read from a file, for ``render_views``.

A views file is either a Mitsuba XML file whose ``<sensor>`` elements are the views (each
loaded by Mitsuba alone, with the file's ``<default>`` values; anything else in the file is
ignored, so a scene file's own sensors serve too), or a JSON list of look-at cameras::

    [{"origin": [x, y, z], "target": [x, y, z], "up": [x, y, z], "fov": 45,
      "width": 320, "height": 180, "spp": 64, "name": "hall", "fov_axis": "x"}, ...]

``origin``, ``target``, ``up`` and ``fov`` (degrees, in (0, 180)) are required. What a JSON
view leaves out comes from the solved scene's sensor (``base``): its film size, filter and
clip distances (``fov_axis`` defaults to Mitsuba's ``x``); without one a 256 x 256 film with
Mitsuba's default (Gaussian) filter. A JSON view's ``spp`` is its own (``render --spp``
overrides it); an XML sensor's sampler counts as a scene sensor's does for a plain render
(``--spp``, else the solve's, else the sampler's).
Every problem is one ``DiffradError`` naming the file and the entry.
"""

from __future__ import annotations

import json
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError

# Up at an angle theta to the view direction sets the roll through the float32 cross product
# up x d, whose rounding (u32 = 6e-8 relative) turns the roll by about u32 / sin(theta): at
# sin(theta) >= 1e-3 that is <= 6e-5 rad, under a pixel of a 10,000-pixel film at the
# default 39 degree fov (6.9e-5 rad); nearer parallel the roll is rounding, at 0 undefined.
MIN_UP_SINE = 1e-3
FLOAT32 = np.finfo(np.float32)
JSON_KEYS = {"origin", "target", "up", "fov", "fov_axis", "width", "height", "spp", "name"}
REQUIRED = ("origin", "target", "up", "fov")
FOV_AXES = ("x", "y", "diagonal", "smaller", "larger")
DEFAULT_FILM = (256, 256)
DEFAULT_SPP = 64  # a JSON view's sampler without the scene's sensor (as --lookat's)


@dataclass(frozen=True)
class View:
    """One camera of a walkthrough: ``label`` names it in messages (``file: view 3 'hall'``),
    ``name`` its output files (``view_003_hall``), ``spp`` its own sample count (None: the
    render's)."""

    label: str
    name: str
    sensor: object  # mi.Sensor
    spp: int | None


def _text(v) -> str:
    return ",".join(f"{x:g}" for x in v)


def fov_problem(value: float) -> str | None:
    """Why ``value`` is no perspective field of view, as Mitsuba stores it (float32, with
    tan(fov / 2) a normal float32: 0 and 180 have no finite camera), or None."""
    stored = float(np.float32(value)) if math.isfinite(value) else math.nan
    half = math.tan(math.radians(stored) / 2) if 0 < stored < 180 else math.nan
    if not FLOAT32.tiny <= half <= FLOAT32.max:  # NaN too
        return f"{value} must be a field of view in (0, 180) degrees"
    return None


def look_at_problem(origin, target, up, names=("ORIGIN", "TARGET", "UP")) -> str | None:
    """Why a look-at defines no view, as Mitsuba's float32 transform would see it, or None:
    origin = target (no direction), up of zero length or parallel to the view direction (no
    roll), or coordinates beyond float32."""
    with np.errstate(over="ignore"):  # a coordinate beyond float32 becomes inf: refused below
        o, t, u = (np.asarray(v, dtype=np.float32).astype(np.float64) for v in (origin, target, up))
    if not all(np.all(np.isfinite(v)) for v in (o, t, u)):
        return "coordinates beyond float32's range (3.4e38)"
    d = t - o
    length, up_length = float(np.linalg.norm(d)), float(np.linalg.norm(u))
    if not FLOAT32.tiny <= length <= FLOAT32.max:
        return (f"{names[0]} {_text(origin)} and {names[1]} {_text(target)} must be distinct "
                "points (no view direction)")  # fmt: skip
    if not FLOAT32.tiny <= up_length <= FLOAT32.max:
        return f"{names[2]} {_text(up)} must be a nonzero vector"
    sine = float(np.linalg.norm(np.cross(d / length, u / up_length)))
    if not sine >= MIN_UP_SINE:
        return (f"{names[2]} {_text(up)} is parallel to the view direction {names[1]} - "
                f"{names[0]} (sine of their angle {sine:.2g} < {MIN_UP_SINE:g}): it sets no "
                "roll")  # fmt: skip
    return None


def _file_name(k: int, name: str | None) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name or "").strip("._")[:40]
    return f"view_{k:03d}" + (f"_{safe}" if safe else "")


def _label(path: str, k: int, name: str | None) -> str:
    return f"{path}: view {k}" + (f" {name!r}" if name else "")


def load_views(path: str, base=None) -> list[View]:
    """The views of the file ``path`` (module docstring); ``base``, the solved scene's sensor
    (or None), fills in what a JSON view leaves out."""
    if not os.path.isfile(path):
        raise DiffradError(f"--views {path}: no such file")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise DiffradError(f"--views {path}: cannot read it ({exc.strerror})") from None
    head = data.lstrip()[:1]
    if path.lower().endswith(".json") or head in (b"[", b"{"):
        views = _json_views(path, data, base)
    elif path.lower().endswith(".xml") or head == b"<":
        views = _xml_views(path, data)
    else:
        raise DiffradError(f"--views {path}: neither a JSON list of views nor Mitsuba XML")
    if not views:
        raise DiffradError(f"--views {path}: holds no view")
    return views


# -- JSON --------------------------------------------------------------------------------
def _json_views(path: str, data: bytes, base) -> list[View]:
    try:
        entries = json.loads(data)
    except UnicodeDecodeError:
        raise DiffradError(f"--views {path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise DiffradError(
            f"--views {path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    if not isinstance(entries, list):
        raise DiffradError(f"--views {path}: must be a JSON list of views, not a {_kind(entries)}")
    return [_json_view(path, k, entry, base) for k, entry in enumerate(entries)]


def _kind(value) -> str:
    return {dict: "object", list: "list", str: "string", bool: "boolean"}.get(
        type(value), "number" if isinstance(value, (int, float)) else "null"
    )


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _json_view(path: str, k: int, entry, base) -> View:
    if not isinstance(entry, dict):
        raise DiffradError(f"{path}: view {k}: must be an object, not a {_kind(entry)}")
    name = entry.get("name")
    if name is not None and not isinstance(name, str):
        raise DiffradError(f"{path}: view {k}: 'name' must be a string")
    where = _label(path, k, name)
    unknown = sorted(set(entry) - JSON_KEYS)
    if unknown:
        raise DiffradError(
            f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(JSON_KEYS))})"
        )
    missing = [key for key in REQUIRED if key not in entry]
    if missing:
        raise DiffradError(f"{where}: missing {missing[0]!r}")
    vectors = []
    for key in ("origin", "target", "up"):
        v = entry[key]
        if not (isinstance(v, list) and len(v) == 3 and all(_number(x) for x in v)
                and all(math.isfinite(x) for x in v)):  # fmt: skip
            raise DiffradError(f"{where}: {key!r} must be a list of 3 finite numbers, not {v!r}")
        vectors.append([float(x) for x in v])
    problem = look_at_problem(*vectors, names=("origin", "target", "up"))
    if problem:
        raise DiffradError(f"{where}: {problem}")
    fov = entry["fov"]
    if not _number(fov):
        raise DiffradError(f"{where}: 'fov' must be a number of degrees, not {fov!r}")
    problem = fov_problem(float(fov))
    if problem:
        raise DiffradError(f"{where}: 'fov' {problem}")
    axis = entry.get("fov_axis", "x")
    if axis not in FOV_AXES:
        raise DiffradError(f"{where}: 'fov_axis' {axis!r}: choose {', '.join(FOV_AXES)}")
    ints = {}
    for key in ("width", "height", "spp"):
        if key in entry:
            v = entry[key]
            if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
                raise DiffradError(f"{where}: {key!r} must be a positive integer, not {v!r}")
            ints[key] = v
    width, height = DEFAULT_FILM
    film = {"type": "hdrfilm"}
    near_far = {}
    count = DEFAULT_SPP
    if base is not None:
        width, height = (int(x) for x in base.film().size())
        count = int(base.sampler().sample_count())
        film["rfilter"] = base.film().rfilter()
        if hasattr(base, "near_clip"):
            near_far = {"near_clip": float(base.near_clip()), "far_clip": float(base.far_clip())}
    film["width"], film["height"] = ints.get("width", width), ints.get("height", height)
    origin, target, up = vectors
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": float(fov),
            "fov_axis": axis,
            **near_far,
            "to_world": _look_at(origin, target, up),
            "film": film,
            "sampler": {"type": "independent", "sample_count": ints.get("spp", count)},
        }
    )
    return View(where, _file_name(k, name), sensor, ints.get("spp"))


def _look_at(origin, target, up):
    """The look-at transform as Mitsuba's XML parser makes it (in double, then float32): a
    JSON view of a scene's own camera is then that camera, bit for bit (float32's look_at
    rounds its axes differently, 0.99999994 for 1)."""
    m = mi.ScalarTransform4d().look_at(origin=origin, target=target, up=up).matrix
    return mi.ScalarTransform4f(np.array(m, dtype=np.float64).tolist())


# -- XML ---------------------------------------------------------------------------------
def _xml_views(path: str, data: bytes) -> list[View]:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise DiffradError(f"--views {path}: not valid XML ({exc})") from None
    if root.tag not in ("scene", "sensor"):
        raise DiffradError(f"--views {path}: the root element must be <scene> or <sensor>, "
                           f"not <{root.tag}>")  # fmt: skip
    version = root.get("version", "3.0.0")
    sensors = [root] if root.tag == "sensor" else [e for e in root if e.tag == "sensor"]
    if not sensors:
        raise DiffradError(f"--views {path}: no <sensor> element")
    defaults = "".join(ET.tostring(e, encoding="unicode") for e in root if e.tag == "default")
    resolver = mi.file_resolver()
    local = mi.FileResolver(resolver)  # paths in a sensor are the file's (as load_file's)
    local.prepend(os.path.dirname(os.path.abspath(path)))
    views = []
    for k, element in enumerate(sensors):
        name = element.get("id") or element.get("name")
        where = _label(path, k, name)
        text = ET.tostring(element, encoding="unicode")
        mi.set_file_resolver(local)
        try:
            scene = mi.load_string(f'<scene version="{version}">{defaults}{text}</scene>')
        except Exception as exc:  # Mitsuba's parser raises RuntimeError with its own context
            raise DiffradError(f"{where}: {_mitsuba_message(exc)}") from None
        finally:
            mi.set_file_resolver(resolver)
        (sensor,) = scene.sensors()
        # A Mitsuba sensor always has a sampler: its count is the view's as a scene sensor's
        # is for a plain render (the render's --spp, else the solve's, else the sampler's).
        views.append(View(where, _file_name(k, name), sensor, None))
    return views


def _mitsuba_message(exc: Exception) -> str:
    """The gist of a Mitsuba loading error: its last non-empty line, without the
    ``[file.cpp:123]`` prefix and the string-source position."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    text = lines[-1] if lines else type(exc).__name__
    return re.sub(r"^\[[^\]]*\]\s*", "", text)
