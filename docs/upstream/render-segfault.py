"""Minimal reproducer: an area emitter that outlives its shape crashes the next symbolic call
over emitters (Mitsuba 3.9.1, Dr.Jit 1.5.0, llvm_ad_rgb). See render-segfault.md.

    python docs/upstream/render-segfault.py          # SIGSEGV (exit 139)
    python docs/upstream/render-segfault.py --keep   # prints the pdf: the old scene kept alive

An emitter holds its shape as a raw pointer (``Endpoint::m_shape``), while the shape holds
the emitter by reference: a Python reference to the emitter keeps it alive after its scene
and shape are freed. A symbolic virtual call over ``EmitterPtr`` traces *every* registered
emitter instance, not only those of the scene rendered, so the stale emitter's
``AreaLight::pdf_direction`` is traced too and calls ``m_shape->pdf_direction()`` through a
freed object. Whether it crashes depends on whether the freed memory was reused; step 2
makes that certain here.
"""

import gc
import sys

import drjit as dr
import mitsuba as mi

mi.set_variant("llvm_ad_rgb")


def emitting_scene():
    return mi.load_dict(
        {"type": "scene", "light": {"type": "rectangle", "emitter": {"type": "area"}}}
    )


# 1. Keep an area emitter, drop the scene and with it the shape the emitter is attached to.
old = emitting_scene()
kept = old.emitters()[0]  # a Python reference: the emitter stays alive (and registered)
if "--keep" not in sys.argv:
    del old  # the rectangle is freed: kept's m_shape now dangles
gc.collect()

# 2. Reuse the freed memory, as any later allocation may (here: all of it, every time).
junk = [bytearray(b"\x41" * n) for n in range(256, 4096, 8) for _ in range(4)]

# 3. A symbolic call over the new scene's emitters (what the path tracer does for MIS)
#    traces every registered Emitter, `kept` included.
scene = emitting_scene()
it = dr.zeros(mi.Interaction3f, 8)
ds = dr.zeros(mi.DirectionSample3f, 8)
ds.d, ds.n, ds.dist = mi.Vector3f(0, 0, -1), mi.Vector3f(0, 0, 1), 1.0
ds.emitter = mi.EmitterPtr(scene.emitters()[0])
print(scene.pdf_emitter_direction(it, ds))  # SIGSEGV in AreaLight::pdf_direction
