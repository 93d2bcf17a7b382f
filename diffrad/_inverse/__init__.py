"""Stage 6, inverse radiosity.

In: a ``Scene``, its ``Patches``, ``FormFactors``, camera weights and target images. Out:
``FitResult``: fitted emission and reflectance (per shape, per patch, per texel) and exposures
with uncertainties and the optimiser's history. ``_model`` is the one forward model (the
batched solve, the Dr.Jit ``CustomOp``, the camera maps and views, the objective with its
adjoint gradient, its JVP); ``_unknowns`` says which patches (or emitters) each unknown
moves; ``_problem`` holds the ``FitProblem``, the checks and the result; the optimisers are
strategies over the model: variable projection and optimistix (``_fit``, whose ``fit``
picks one from the problem), L-BFGS-B (``_mapfit``); ``_jax`` is the only module that
converts between Dr.Jit and JAX.
"""
