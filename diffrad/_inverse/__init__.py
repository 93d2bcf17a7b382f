"""Stage 6, inverse radiosity.

In: a ``Scene``, its ``Patches``, ``FormFactors``, camera weights and target images. Out:
``FitResult`` (``_fit``): fitted per-shape emission and reflectance with uncertainties and
the optimiser's history; ``MapFitResult`` (``_mapfit``): emission and reflectance maps (one
unknown per patch, ``_unknowns`` says which patches and their priors), per-shape values and
exposures, fitted matrix-free by L-BFGS-B on adjoint gradients. ``_adjoint`` differentiates
the solve in Dr.Jit (one ``dr.CustomOp``), ``_jax`` is the only module that converts between
Dr.Jit and JAX, ``_shapes`` maps per-shape parameters onto patches.
"""
