"""Stage 4, solvers.

In: ``Patches`` and ``FormFactors``. Out: ``Solution`` (``_solution``): B per patch, with
method, iterations, residual, history and status. ``_operator`` holds F in Dr.Jit for every
Dr.Jit solve (forward, tangent and adjoint) with the one Jacobi loop; one module per method
(``_gauss_seidel``, ``_direct``, ``_southwell``, ``_progressive``), dispatched by ``_solve``.
``_relight`` builds a light basis by linearity; ``_saved`` stores a solution for new views.
"""
