"""Derivatives of the radiosity solve in Dr.Jit: B(E, rho) with (I - diag(rho) F) B = E.

``radiosity(E, rho, operator)`` is one ``dr.CustomOp`` ("RadiositySolve"):

* eval: Jacobi, B <- E + rho * (F B), to a relative tolerance (or BiCGSTAB, ``solver``);
* forward: the tangent system (I - diag(rho) F) dB = dE + drho * (F B), by the same solver;
* backward: the adjoint system (I - diag(rho) F)^T lam = dL/dB, i.e.
  lam <- g + F^T (rho * lam), by the same solver on the transposed sparse structure (the CSR
  rows and columns swapped: (diag(rho) F)^T = F^T diag(rho)); then dL/dE = lam and
  dL/drho = lam * (F B).

The solver is ``RadiosityOperator.solve`` (``diffrad._solvers._operator``, the operator that
holds F for every solver): one routine for the primal, tangent and adjoint systems, batched
over right-hand sides (the JAX bridge solves a Jacobian's columns in one go). ``solver=``
picks its method: "jacobi" (default) or "bicgstab" (``diffrad._solvers._krylov``, on the
same primal, tangent and transposed systems; its iteration count does not grow like
1 / (1 - rho), so it is the one to use at reflectance near 1).

``method="unrolled"`` instead records K Jacobi iterations with Dr.Jit's AD (a reference for
the implicit derivative, and what one gets without a custom operation).
"""

from __future__ import annotations

import drjit as dr

from .._core._errors import DiffradError
from .._solvers._operator import DEFAULT_MAX_ITER, OPERATOR_METHODS, RadiosityOperator

METHODS = ("implicit", "unrolled")
SOLVERS = OPERATOR_METHODS  # of the implicit solves: "jacobi", "bicgstab"


class RadiositySolve(dr.CustomOp):
    """B = (I - diag(rho) F)^-1 E with implicit forward and adjoint derivatives."""

    def eval(self, E, rho, operator: RadiosityOperator, tol, max_iter, solver="jacobi"):
        self.op, self.tol, self.max_iter, self.solver = operator, tol, max_iter, solver
        self.rho = operator.Array3(rho)
        B, self.stats = operator.solve(E, rho, tol=tol, max_iter=max_iter, method=solver)
        self.FB = operator.F(B)
        dr.eval(self.FB)
        self.tangent_stats = self.adjoint_stats = None
        return B

    def _grad(self, value):
        return value if isinstance(value, self.op.Array3) else dr.zeros(self.op.Array3, self.op.n)

    def forward(self):
        rhs = self._grad(self.grad_in("E")) + self._grad(self.grad_in("rho")) * self.FB
        dB, self.tangent_stats = self.op.solve(
            rhs, self.rho, tol=self.tol, max_iter=self.max_iter, method=self.solver
        )
        self.set_grad_out(dB)

    def backward(self):
        lam, self.adjoint_stats = self.op.solve(
            self._grad(self.grad_out()),
            self.rho,
            transpose=True,
            tol=self.tol,
            max_iter=self.max_iter,
            method=self.solver,
        )
        self.set_grad_in("E", lam)
        self.set_grad_in("rho", lam * self.FB)

    def name(self):
        return "RadiositySolve"


def radiosity(
    E,
    rho,
    operator: RadiosityOperator,
    *,
    method: str = "implicit",
    tol: float | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    iterations: int | None = None,
    solver: str = "jacobi",
):
    """Differentiable B(E, rho) (Array3 per patch, in the operator's precision).

    ``method="implicit"``: the ``RadiositySolve`` custom operation (``solver`` "jacobi" or
    "bicgstab" to ``tol``; derivatives by the tangent and adjoint solves, by the same
    solver). ``method="unrolled"``: exactly ``iterations`` Jacobi steps
    B_{k+1} = E + rho * F B_k from B_0 = E, recorded by AD.
    """
    if method not in METHODS:
        raise DiffradError(f"method {method!r}: choose one of {', '.join(METHODS)}")
    if solver not in SOLVERS:
        raise DiffradError(f"solver {solver!r}: choose one of {', '.join(SOLVERS)}")
    E = operator.Array3(E)
    rho = operator.Array3(rho)
    for name, v in (("E", E), ("rho", rho)):
        if dr.width(v) != operator.n:
            raise DiffradError(f"{name} has {dr.width(v)} entries: expected {operator.n}")
    if method == "implicit":
        if iterations is not None:
            raise DiffradError("iterations= is for method='unrolled'; implicit uses tol=")
        return dr.custom(RadiositySolve, E, rho, operator, tol, max_iter, solver)
    if not (isinstance(iterations, int) and iterations > 0):
        raise DiffradError(
            f"method='unrolled' needs iterations= a positive integer, not {iterations!r}"
        )
    B = E
    for _ in range(iterations):
        B = E + rho * operator.F(B)
        dr.eval(B)
    return B
