"""Stage 6, inverse radiosity.

In: a ``Scene``, its ``Patches``, ``FormFactors``, camera weights and target images. Out:
``FitResult``: fitted emission and reflectance (per shape, per patch, per texel) and exposures
with uncertainties and the optimiser's history. ``_model`` is the one forward model (the
batched solve, the Dr.Jit ``CustomOp``, the camera maps and views, the objective with its
adjoint gradient); ``_unknowns`` says which patches each unknown moves; the optimisers are
strategies over it: variable projection and optimistix (``_fit``), L-BFGS-B (``_mapfit``);
``_jax`` is the only module that converts between Dr.Jit and JAX.
"""
