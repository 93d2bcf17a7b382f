"""Stage 6, inverse radiosity.

In: a ``Scene``, its ``Patches``, ``FormFactors``, camera weights and target images. Out:
``FitResult`` (``_fit``): fitted per-shape emission and reflectance with uncertainties and
the optimiser's history. ``_adjoint`` differentiates the solve in Dr.Jit (one ``dr.CustomOp``),
``_jax`` is the only module that converts between Dr.Jit and JAX, ``_shapes`` maps per-shape
parameters onto patches.
"""
