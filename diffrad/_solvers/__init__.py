"""Stage 4, solvers.

In: ``Patches`` and ``FormFactors``. Out: ``Solution`` (``_solution``): B per patch, with
method, iterations, residual, history and status. ``_operator`` holds F in Dr.Jit for every
Dr.Jit solve (forward, tangent and adjoint) with the one Jacobi loop; ``_krylov`` holds
BiCGSTAB and CG on it; one module per other method (``_gauss_seidel``, ``_direct``,
``_southwell``, ``_progressive``), dispatched by ``_solve`` (and its ``auto`` rule);
``_convergence`` refuses a closed reflectance-1 enclosure holding light.
``_relight`` builds a light basis by linearity; ``_saved`` stores a solution for new views.
"""
