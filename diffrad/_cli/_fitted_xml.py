"""``fitted.xml``: the input scene's XML with fitted values substituted, ready to path-trace."""

from __future__ import annotations

import copy
import os
import xml.etree.ElementTree as ET

import numpy as np

from .._core._errors import DiffradError
from .._scene._emitters import BITMAP, kind_of


def _fmt(values) -> str:
    return ", ".join(f"{float(v):.9g}" for v in values)


def _bitmap(name: str, filename: str) -> ET.Element:
    """A bitmap texture of one texel per triangle: nearest filtering, so each triangle shows
    its own value."""
    tex = ET.Element("texture", {"type": "bitmap", "name": name})
    ET.SubElement(tex, "string", {"name": "filename", "value": filename})
    ET.SubElement(tex, "string", {"name": "filter_type", "value": "nearest"})
    ET.SubElement(tex, "boolean", {"name": "raw", "value": "true"})  # linear values
    return tex


def _set_property(parent: ET.Element, name: str, values=None, *, texture=None) -> ET.Element:
    """Replace the child property ``name`` (rgb, spectrum, texture, float...) by an rgb, or
    by a bitmap texture of file ``texture``."""
    index = len(parent)
    for k, child in enumerate(list(parent)):
        if child.get("name") == name:
            index = min(index, k)
            parent.remove(child)
    if texture is not None:
        prop = _bitmap(name, texture)
    else:
        prop = ET.Element("rgb", {"name": name, "value": _fmt(values)})
    parent.insert(index, prop)
    return prop


def _diffuse_of(bsdf: ET.Element, sid: str, by_id: dict) -> ET.Element:
    """The diffuse BSDF element inside ``bsdf`` (itself, or a twosided's nested one)."""
    kind = bsdf.get("type")
    if kind == "diffuse":
        return bsdf
    if kind == "twosided":
        inner = [c for c in bsdf if c.tag in ("bsdf", "ref")]
        if len(inner) == 1:
            child = inner[0]
            if child.tag == "ref":
                raise DiffradError(
                    f"shape {sid!r}: its twosided BSDF refers to BSDF {child.get('id')!r}; "
                    "write it inline to fit the reflectance"
                )
            return _diffuse_of(child, sid, by_id)
    raise DiffradError(
        f"shape {sid!r}: BSDF type {kind!r} is not diffuse; its reflectance cannot be written "
        "to fitted.xml"
    )


class FittedScene:
    """The scene's XML with values substituted: the emitter radiance of a shape (added if it
    had none) and the reflectance of its diffuse BSDF. A BSDF shared through ``<ref>`` with
    other shapes is copied, so that only the fitted shape changes."""

    def __init__(self, path: str):
        try:
            parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
            self.tree = ET.parse(path, parser=parser)
        except (ET.ParseError, OSError) as exc:
            raise DiffradError(
                f"{path}: cannot parse the XML to write fitted.xml ({exc})"
            ) from None
        self.path = path
        self.root = self.tree.getroot()
        # <string name="filename"> elements this class wrote: already relative to the output
        self.generated: list[ET.Element] = []

    def _shape(self, sid: str) -> ET.Element:
        found = [e for e in self.root.iter("shape") if e.get("id") == sid]
        if not found:
            raise DiffradError(
                f'shape {sid!r} is not in {self.path} as <shape id="{sid}"> (an '
                "included file, or a shape without an id?); give it an id in the XML"
            )
        return found[0]

    def set_mesh(self, sid: str, filename: str) -> None:
        """Make shape ``sid`` a PLY mesh (world-space triangles, front winding): a map's
        patches with the texture coordinates of its per-triangle bitmap. Its BSDF and
        emitter are kept; its geometry parameters (file, transform, radius...) go."""
        shape = self._shape(sid)
        for child in list(shape):
            if child.tag is not ET.Comment and child.tag not in ("bsdf", "ref", "emitter"):
                shape.remove(child)
        shape.set("type", "ply")
        name = ET.Element("string", {"name": "filename", "value": filename})
        shape.insert(0, name)
        shape.insert(1, ET.Element("boolean", {"name": "face_normals", "value": "true"}))
        self.generated.append(name)

    def check_textures(self, sid: str, keep: str) -> None:
        """A mapped shape gets new texture coordinates (its map's atlas), so any texture on it
        other than its maps' (file ``keep``) — a bitmap reflectance, a bump or normal map, a
        textured radiance — would be read at the wrong places: refuse it, naming the shape."""
        shape = self._shape(sid)
        by_id = {e.get("id"): e for e in self.root if e.tag == "bsdf" and e.get("id")}
        parts = [c for c in shape if c.tag in ("bsdf", "emitter")]
        parts += [by_id[r.get("id")] for r in shape if r.tag == "ref" and r.get("id") in by_id]
        for part in parts:
            for tex in part.iter("texture"):
                name = tex.find("string[@name='filename']")
                if name is None or name.get("value") != keep:
                    raise DiffradError(
                        f"shape {sid!r} keeps a {tex.get('type')} texture ({tex.get('name')!r}) "
                        "that a map's new texture coordinates would misplace: fit a map of "
                        "that quantity too, or no map of this shape"
                    )

    def set_emission(self, sid: str, radiance=None, *, texture: str | None = None) -> None:
        shape = self._shape(sid)
        emitters = [c for c in shape if c.tag == "emitter"]
        if emitters:
            emitter = emitters[0]
            if emitter.get("type") != "area":
                raise DiffradError(f"shape {sid!r}: emitter type {emitter.get('type')!r}")
        else:
            emitter = ET.SubElement(shape, "emitter", {"type": "area"})
        self._written(_set_property(emitter, "radiance", radiance, texture=texture))

    def set_reflectance(self, sid: str, rho=None, *, texture: str | None = None) -> None:
        shape = self._shape(sid)
        by_id = {e.get("id"): e for e in self.root if e.tag == "bsdf" and e.get("id")}
        inline = [c for c in shape if c.tag == "bsdf"]
        refs = [c for c in shape if c.tag == "ref" and c.get("name") in (None, "bsdf")]
        if inline:
            bsdf = inline[0]
        elif refs:
            ref = refs[0]
            bid = ref.get("id")
            if bid not in by_id:
                raise DiffradError(f"shape {sid!r}: BSDF {bid!r} is not a top-level <bsdf>")
            users = [r for r in self.root.iter("ref") if r.get("id") == bid]
            bsdf = by_id[bid]
            if len(users) > 1:  # shared: this shape gets its own copy
                new_id, k = f"{bid}__{sid}", 1
                while new_id in by_id:
                    new_id, k = f"{bid}__{sid}_{k}", k + 1
                bsdf = copy.deepcopy(bsdf)
                bsdf.set("id", new_id)
                pos = list(self.root).index(by_id[bid])
                self.root.insert(pos + 1, bsdf)
                ref.set("id", new_id)
        else:
            raise DiffradError(f"shape {sid!r} has no BSDF in {self.path}")
        self._written(_set_property(_diffuse_of(bsdf, sid, by_id), "reflectance", rho,
                                    texture=texture))  # fmt: skip

    def emitter_type(self, eid: str) -> str:
        """The type (plugin) of emitter ``eid`` (its id, or the type of the scene's one
        top-level emitter of that type without an id, as ``_inverse._unknowns.emitter_ids``
        names it), one whose strength fitted.xml can scale (``_scene._emitters.KINDS``)."""
        found, part = self._find_emitter(eid), None
        base, dot, name = eid.rpartition(".")
        if not found and dot:  # a part of an emitter (a sunsky's ID.sun, ID.sky)
            found = self._find_emitter(base)
            parts = {p: prop for p, prop, _ in kind_of(found[0].get("type")).parts} if found else {}
            if found and name not in parts:  # the emitter is there: the part's name is wrong
                named = ", ".join(f"{base}.{p}" for p in parts) or "none: it has no parts"
                raise DiffradError(f"emitter {base!r} has no part {name!r} (its parts: {named})")
            found, part = (found, parts[name]) if name in parts else ([], None)
        if not found:
            raise DiffradError(
                f'emitter {eid!r} is not in {self.path} as <emitter id="{eid}">, nor is it the '
                "type of its one emitter without an id; give it an id in the XML"
            )
        kind = found[0].get("type")
        if kind_of(kind).strength is None and not kind_of(kind).parts:
            raise DiffradError(f"emitter {eid!r}: fitted.xml cannot scale a {kind!r} emitter")
        self._emitters = getattr(self, "_emitters", {}) | {eid: (found[0], part)}
        return kind

    def _find_emitter(self, eid: str) -> list:
        found = [e for e in self.root.iter("emitter") if e.get("id") == eid]
        if not found and eid != "area":  # the one emitter of type eid without an id
            found = [e for e in self.root if e.tag == "emitter" and e.get("type") == eid
                     and e.get("id") is None]  # fmt: skip
            found = found if len(found) == 1 else []
        return found

    def scale_emitter(self, eid: str, scale, *, bitmap: str | None = None, out: str = "") -> None:
        """Multiply emitter ``eid``'s strength by the RGB ``scale``: its intensity,
        irradiance or radiance (rgb or one value); an envmap's bitmap, written scaled to
        ``out``/``bitmap`` (``bitmap`` relative to the fitted XML, as it names it); a part's
        float scale (a sunsky's ``ID.sun``: its sun_scale) by the one value of ``scale``."""
        kind = kind_of(self.emitter_type(eid))
        (emitter, part), scale = self._emitters[eid], np.asarray(scale, dtype=np.float64)
        if kind.parts:
            names = ", ".join(f"{eid}.{p}" for p, _, _ in kind.parts)
            if part is None:
                raise DiffradError(f"emitter {eid!r}: a {kind.plugin}'s strength is the scales "
                                   f"of its parts: scale {names}")  # fmt: skip
            if not np.all(scale == scale.ravel()[0]):
                raise DiffradError(f"emitter {eid!r}: its {part} is one number, not the RGB "
                                   f"{_fmt(scale.ravel())}")  # fmt: skip
            old = [c for c in emitter if c.get("name") == part]
            try:
                value = float(old[0].get("value", "")) if old else 1.0
            except ValueError:
                raise DiffradError(f"emitter {eid!r}: its {part} is not one number") from None
            for child in old:
                emitter.remove(child)
            scaled = _fmt([value * scale.ravel()[0]])
            emitter.append(ET.Element("float", {"name": part, "value": scaled}))
            return
        prop = kind.strength
        if prop == BITMAP:
            import mitsuba as mi

            from .._core._imageio import write_exr

            name = emitter.find("string[@name='filename']")
            src = os.path.join(os.path.dirname(os.path.abspath(self.path)), name.get("value"))
            rgb = mi.Bitmap(src).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32,
                                         srgb_gamma=False)  # fmt: skip
            os.makedirs(os.path.dirname(os.path.join(out, bitmap)), exist_ok=True)
            write_exr(os.path.join(out, bitmap), (np.array(rgb) * scale).astype(np.float32))
            name.set("value", bitmap)
            self.generated.append(name)
            return
        old = [c for c in emitter if c.get("name") == prop]
        text = old[0].get("value", "") if old else "1"
        try:
            value = np.array([float(v) for v in text.replace(",", " ").split()])
        except ValueError:
            value = np.zeros(0)
        if value.size not in (1, 3):
            raise DiffradError(f"emitter {eid!r}: its {prop} {text!r} is not an RGB or one value")
        _set_property(emitter, prop, value * scale)

    def _written(self, prop: ET.Element) -> None:
        name = prop.find("string[@name='filename']")
        if name is not None:  # a map's bitmap
            self.generated.append(name)

    def write(self, out_path: str) -> None:
        """Write, with relative file names re-expressed relative to the new location."""
        src = os.path.dirname(os.path.abspath(self.path))
        dst = os.path.dirname(os.path.abspath(out_path))
        for e in self.root.iter("string"):
            if e.get("name") == "filename":
                value = e.get("value", "")
                generated = any(e is g for g in self.generated)
                if value and not generated and not os.path.isabs(value) and "$" not in value:
                    e.set("value", os.path.relpath(os.path.join(src, value), dst))
        ET.indent(self.tree, space="    ")
        self.tree.write(out_path, encoding="utf-8", xml_declaration=True)
