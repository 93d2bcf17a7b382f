"""Closed-form form factors from Howell's catalogue (J. R. Howell, "A Catalog of Radiation
Heat Transfer Configuration Factors"), plus XML builders for their geometries.

Each builder returns a Mitsuba scene body with shapes "1" and "2" (one-sided diffuse
rectangles or disks facing each other as the configuration requires); F is from 1 to 2.
"""

from __future__ import annotations

import math


def parallel_rectangles(a: float, b: float, c: float) -> float:
    """C-11: identical, parallel, directly opposed rectangles a x b at distance c."""
    x, y = a / c, b / c
    x1, y1 = math.sqrt(1 + x * x), math.sqrt(1 + y * y)
    return (2 / (math.pi * x * y)) * (
        math.log(x1 * y1 / math.sqrt(1 + x * x + y * y))
        + x * y1 * math.atan(x / y1)
        + y * x1 * math.atan(y / x1)
        - x * math.atan(x)
        - y * math.atan(y)
    )


def perpendicular_rectangles(w: float, h: float, length: float) -> float:
    """C-14: from a w x l plate to an h x l plate at right angles, sharing the edge of length l."""
    W, H = w / length, h / length
    w2, h2, s = W * W, H * H, W * W + H * H
    log_term = (
        math.log((1 + w2) * (1 + h2) / (1 + s))
        + w2 * math.log(w2 * (1 + s) / ((1 + w2) * s))
        + h2 * math.log(h2 * (1 + s) / ((1 + h2) * s))
    )
    return (1 / (math.pi * W)) * (
        W * math.atan(1 / W)
        + H * math.atan(1 / H)
        - math.sqrt(s) * math.atan(1 / math.sqrt(s))
        + 0.25 * log_term
    )


def coaxial_disks(r1: float, r2: float, h: float) -> float:
    """C-41: from a disk of radius r1 to a coaxial parallel disk of radius r2 at distance h."""
    R1, R2 = r1 / h, r2 / h
    x = 1 + (1 + R2 * R2) / (R1 * R1)
    return 0.5 * (x - math.sqrt(x * x - 4 * (R2 / R1) ** 2))


def element_to_rectangle(a: float, b: float, c: float) -> float:
    """B-3: from a differential element to a parallel a x b rectangle at distance c whose
    corner lies on the element's normal."""
    A, B = a / c, b / c
    a1, b1 = math.sqrt(1 + A * A), math.sqrt(1 + B * B)
    return (1 / (2 * math.pi)) * (A / a1 * math.atan(B / a1) + B / b1 * math.atan(A / b1))


_DIFFUSE = '<bsdf type="diffuse"/>'


def _rect(sid: str, transform: str) -> str:
    return (
        f'<shape type="rectangle" id="{sid}">{_DIFFUSE}'
        f'<transform name="to_world">{transform}</transform></shape>'
    )


def parallel_rectangles_xml(a: float, b: float, c: float) -> str:
    """Plate 1 in z=0 facing +z, plate 2 in z=c facing -z (Mitsuba rectangles span [-1, 1]^2)."""
    s = f'<scale x="{a / 2}" y="{b / 2}"/>'
    return _rect("1", s) + _rect("2", s + f'<rotate x="1" angle="180"/><translate z="{c}"/>')


def perpendicular_rectangles_xml(w: float, h: float, length: float) -> str:
    """Plate 1: x in [0, w], y in [0, l], z=0, facing +z. Plate 2: x=0, y in [0, l],
    z in [0, h], facing +x. They share the edge x=z=0."""
    p1 = f'<scale x="{w / 2}" y="{length / 2}"/><translate x="{w / 2}" y="{length / 2}"/>'
    # A rectangle rotated by +90 degrees about y faces +x and spans z in [-1, 1] before scaling.
    p2 = (
        f'<scale x="{h / 2}" y="{length / 2}"/><rotate y="1" angle="90"/>'
        f'<translate y="{length / 2}" z="{h / 2}"/>'
    )
    return _rect("1", p1) + _rect("2", p2)


def coaxial_disks_xml(r1: float, r2: float, h: float) -> str:
    """Disk 1 of radius r1 in z=0 facing +z; disk 2 of radius r2 in z=h facing -z."""
    d1 = (
        f'<shape type="disk" id="1">{_DIFFUSE}<transform name="to_world">'
        f'<scale value="{r1}"/></transform></shape>'
    )
    d2 = (
        f'<shape type="disk" id="2">{_DIFFUSE}<transform name="to_world"><scale value="{r2}"/>'
        f'<rotate x="1" angle="180"/><translate z="{h}"/></transform></shape>'
    )
    return d1 + d2


def scene_xml(body: str) -> str:
    return f'<scene version="3.0.0">{body}</scene>'


# Inward-facing faces of the cube [-1, 1]^3: (rotation, translation) of a unit rectangle.
BOX_FACES = {
    "bottom": ("", (0, 0, -1)),
    "top": ('<rotate x="1" angle="180"/>', (0, 0, 1)),
    "left": ('<rotate y="1" angle="90"/>', (-1, 0, 0)),
    "right": ('<rotate y="1" angle="-90"/>', (1, 0, 0)),
    "front": ('<rotate x="1" angle="-90"/>', (0, -1, 0)),
    "back": ('<rotate x="1" angle="90"/>', (0, 1, 0)),
}


def box_xml(reflectance, emitting=(), radiance: float = 1.0) -> str:
    """A whole scene: the closed cube [-1, 1]^3 as six inward-facing diffuse rectangles named
    after ``BOX_FACES``; ``reflectance`` is one value or one per face, the faces in
    ``emitting`` emit ``radiance`` (E = pi radiance)."""
    shapes = ""
    for name, (rot, t) in BOX_FACES.items():
        rho = reflectance[name] if isinstance(reflectance, dict) else reflectance
        emitter = (
            f'<emitter type="area"><rgb name="radiance" value="{radiance!r}"/></emitter>'
            if name in emitting
            else ""
        )
        shapes += (
            f'<shape type="rectangle" id="{name}"><transform name="to_world">{rot}'
            f'<translate x="{t[0]}" y="{t[1]}" z="{t[2]}"/></transform>'
            f'<bsdf type="diffuse"><rgb name="reflectance" value="{rho!r}"/></bsdf>'
            f"{emitter}</shape>"
        )
    return f'<scene version="3.0.0">{shapes}</scene>'


def small_cornell_xml(src: str, size: int = 32, spp: int = 4) -> str:
    """The Cornell box file ``src`` with a ``size``^2 film at ``spp`` samples (fit tests)."""
    xml = open(src).read()
    xml = xml.replace('name="width" value="256"', f'name="width" value="{size}"')
    xml = xml.replace('name="height" value="256"', f'name="height" value="{size}"')
    return xml.replace('name="sample_count" value="64"', f'name="sample_count" value="{spp}"')


def light_and_red_wall(patches):
    """The Cornell box's true light emission (front side) and red-wall reflectance (RGB)."""
    light = patches.shape == patches.shape_ids.index("light")
    red = patches.shape == patches.shape_ids.index("red-wall")
    return patches.emission[light & (patches.patch_side > 0)][0], patches.reflectance[red][0]
