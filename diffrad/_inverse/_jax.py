"""The JAX bridge: the only module that moves data between Dr.Jit and JAX.

``JaxRadiosity`` makes B(E, rho), the solution of (I - diag(rho) F) B = E, a JAX function:

* ``jax.lax.custom_linear_solve`` with ``matvec(B) = B - rho * (F B)`` written in JAX (a
  segment sum over the CSR entries of F), so JAX differentiates the matrix with respect to
  rho itself (tangent right-hand side dE + drho * (F B)); and
* ``solve`` / ``transpose_solve`` calling the Dr.Jit Jacobi solver of
  ``diffrad._solvers._operator.RadiosityOperator`` (``_model.Solves``: primal and transposed
  CSR) through ``jax.pure_callback``, batched: under ``vmap`` (a Jacobian's columns) all
  right-hand sides go to Dr.Jit as one stacked solve.

Forward mode (``jvp``, ``linearize``, ``jacfwd``) and reverse mode (``vjp``, ``grad``)
both work. The Dr.Jit solver is Jacobi by default or BiCGSTAB (``solver="bicgstab"``), on
the primal and the transposed system alike.

``setup()`` turns on float64 in JAX and JAX's persistent compilation cache in
``jax_cache_dir()`` ($XDG_CACHE_HOME/diffrad/jax, else ~/.cache/diffrad/jax), so a second
process reuses compiled XLA programs instead of compiling them again (all but those that
contain the Dr.Jit callback, which JAX does not persist);
``DIFFRAD_JAX_CACHE=0`` switches that off, and a cache directory the user configured for JAX
(``JAX_COMPILATION_CACHE_DIR``) is kept. It is called when a bridge is built, never when
diffrad is imported.

``JaxModel`` is a fit's forward model (``_model.ForwardModel``) from per-shape emission /
reflectance to images, for the optimistix strategies (Gauss-Newton and Levenberg-Marquardt
take forward-mode Jacobians, BFGS reverse-mode gradients): its callback returns the
Jacobian too, for small per-shape fits, so no Jacobian is traced through JAX.
"""

from __future__ import annotations

import math
import os
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._solvers._operator import DEFAULT_MAX_ITER, SolveStats
from ._model import ForwardModel, Solves
from ._problem import unknowns

JAX_CACHE_ENV = "DIFFRAD_JAX_CACHE"  # "0": no persistent compilation cache
# Every program is cached whatever its compile time (JAX's default, 1 s, keeps almost none of
# a fit's) and size; JAX never writes those that hold a host callback, as the optimiser's
# loop does (docs/benchmarks/krylov.md).
JAX_CACHE_MIN_COMPILE_SECONDS = 0.0
_cache_dir_set: str | None = None  # the directory setup() gave JAX, if any


def jax_cache_dir() -> str | None:
    """Where JAX's compiled programs are cached: $XDG_CACHE_HOME/diffrad/jax (else
    ~/.cache/diffrad/jax), or None when ``DIFFRAD_JAX_CACHE=0``."""
    if os.environ.get(JAX_CACHE_ENV, "1").strip() == "0":
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffrad", "jax")


def _setup_compilation_cache() -> None:
    global _cache_dir_set
    from jax.experimental.compilation_cache import compilation_cache

    current = jax.config.jax_compilation_cache_dir
    if current is not None and current != _cache_dir_set:
        return  # the user's own JAX cache directory
    wanted = jax_cache_dir()
    if wanted == current:
        return
    if wanted is None:
        jax.config.update("jax_compilation_cache_dir", None)
    else:
        try:
            os.makedirs(wanted, exist_ok=True)
        except OSError:
            return  # an unwritable cache directory: compile as before
        jax.config.update("jax_compilation_cache_dir", wanted)
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          JAX_CACHE_MIN_COMPILE_SECONDS)  # fmt: skip
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _cache_dir_set = wanted
    # JAX decides once per process whether to use the cache: let it decide again.
    compilation_cache.reset_cache()


def setup() -> None:
    """Float64 on the JAX side (the Dr.Jit solves run in float64 too), and the persistent
    compilation cache (module docstring)."""
    jax.config.update("jax_enable_x64", True)
    _setup_compilation_cache()


def _host_solve(solves, rho: np.ndarray, b: np.ndarray, *, transpose: bool) -> np.ndarray:
    """The Dr.Jit side of the bridge: numpy in, one batched ``Solves`` call, numpy out."""
    rho, b = np.asarray(rho, dtype=np.float64), np.asarray(b, dtype=np.float64)
    shape = np.broadcast_shapes(rho.shape, b.shape)
    n = solves.n
    if shape[-2:] != (n, 3):
        raise DiffradError(f"radiosity solve: arrays of shape {shape}, expected (..., {n}, 3)")
    if not (np.all(np.isfinite(rho)) and np.all(np.isfinite(b))):
        # An optimiser's trial point overflowed: answer NaN (raising inside a JAX
        # callback is undefined behaviour); line searches and trust regions back off.
        return np.full(shape, np.nan)
    batch = int(np.prod(shape[:-2], dtype=np.int64))
    b = np.broadcast_to(b, shape).reshape(batch, n, 3)
    if int(np.prod(rho.shape[:-2], dtype=np.int64)) != 1:
        rho = np.broadcast_to(rho, shape).reshape(batch, n, 3)
        return solves(b, rho, transpose=transpose).reshape(shape)
    # The three channels are independent systems with one F: right-hand sides that use
    # disjoint channels (a Jacobian's columns per RGB parameter) share one vector.
    slot, packed = _pack_channels(np.any(b != 0, axis=1))
    rhs = np.zeros((packed, n, 3))
    v, c = np.nonzero(slot >= 0)
    rhs[slot[v, c], :, c] = b[v, :, c]
    x = solves(rhs, rho.reshape(n, 3), transpose=transpose)
    out = np.zeros((batch, n, 3))
    out[v, :, c] = x[slot[v, c], :, c]
    return out.reshape(shape)


def _pack_channels(used: np.ndarray) -> tuple[np.ndarray, int]:
    """Greedy packing of vectors by the channels they use. ``used``: (batch, 3) bool.
    Returns slot (batch, 3), the packed vector of each used channel (-1: unused), and the
    number of packed vectors. The loop is over the batch (a Jacobian's columns)."""
    slot = np.full(used.shape, -1, dtype=np.int64)
    taken: list[np.ndarray] = []
    for v in range(used.shape[0]):
        need = used[v]
        if not need.any():
            continue
        for s, t in enumerate(taken):  # noqa: B007 (s is used after the loop)
            if not np.any(t & need):
                break
        else:
            s = len(taken)
            taken.append(np.zeros(3, dtype=bool))
        taken[s] |= need
        slot[v, need] = s
    return slot, max(len(taken), 1)


class JaxRadiosity(eqx.Module):
    """B(E, rho) for (n, 3) float64 JAX arrays; built once per form factors. An equinox
    module: its CSR arrays are pytree leaves, the Dr.Jit solver a static field."""

    rows: jax.Array
    cols: jax.Array
    vals: jax.Array
    host: Solves = eqx.field(static=True)  # hashed by identity

    def __init__(
        self,
        ff: FormFactors,
        *,
        tol: float = 1e-12,
        max_iter: int = DEFAULT_MAX_ITER,
        solver: str = "jacobi",
    ):
        setup()
        if not isinstance(ff, FormFactors):  # (its product F x is written in JAX)
            raise DiffradError("JaxRadiosity needs F as a matrix, not hierarchical links")
        self.rows = jnp.asarray(ff.rows, dtype=jnp.int32)
        self.cols = jnp.asarray(ff.indices, dtype=jnp.int32)
        # (nnz, 1), or (nnz, 3) for a coloured F: broadcast against x's channels.
        self.vals = jnp.asarray(ff.values.reshape(ff.nnz, ff.channels), dtype=jnp.float64)
        self.host = Solves(ff, tol=tol, method=solver, max_iter=max_iter, check=False)

    @property
    def n(self) -> int:
        return self.host.n

    @property
    def solves(self) -> list[SolveStats]:
        return self.host.stats

    def F(self, x):
        """F x in JAX, x of shape (n, 3)."""
        return jax.ops.segment_sum(
            self.vals * x[self.cols],
            self.rows,
            num_segments=self.host.n,
            indices_are_sorted=True,
        )

    def _solve(self, rho, b, transpose: bool):
        host = self.host

        def callback(rho_, b_):
            return _host_solve(host, rho_, b_, transpose=transpose)

        out = jax.ShapeDtypeStruct(jnp.shape(b), jnp.float64)
        return jax.pure_callback(callback, out, rho, b, vmap_method="expand_dims")

    def __call__(self, E, rho):
        E = jnp.asarray(E, dtype=jnp.float64)
        rho = jnp.asarray(rho, dtype=jnp.float64)

        def matvec(B):
            return B - rho * self.F(B)

        def solve(_matvec, b):
            return self._solve(rho, b, False)

        def transpose_solve(_vecmat, b):
            return self._solve(rho, b, True)

        return jax.lax.custom_linear_solve(matvec, E, solve, transpose_solve)


class JaxModel(eqx.Module):
    """A fit's images (H, W, 3), one per target, as a JAX function of per-shape emission and
    reflectance (G_e, 3), (G_r, 3): ``_model.ForwardModel``'s over every pixel, through one
    ``pure_callback``. Under differentiation the same callback also returns the Jacobian J
    (one batched tangent solve), and the tangent is J dtheta in JAX: linear, so reverse mode
    (BFGS's gradients) transposes it, as no host callback could be."""

    model: ForwardModel = eqx.field(static=True)  # hashed by identity
    films: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    def __init__(self, problem, emission, reflectance, targets, *, tol: float = 1e-12):
        # emission, reflectance: shape ids; targets: one image per sensor (they set the films
        # and the model's checks, not the images); tol: of every solve (the fits pass their
        # own; 1e-12 as JaxRadiosity's for direct use).
        setup()
        blocks, _ = unknowns(problem, emission=emission, reflectance=reflectance)
        targets = [np.asarray(t, dtype=np.float64) for t in targets]
        free = np.zeros(len(targets), dtype=bool)
        ones = [np.ones(t.shape[:2]) for t in targets]
        self.model = ForwardModel(
            problem,
            blocks,
            ("none",) * len(blocks),
            targets,
            ones,
            free,
            1.0,
            tol,
            np.random.default_rng(0),
            # Jacobi: a fixed iteration is a smooth function of theta, where BiCGSTAB's
            # answer moves by its tolerance from point to point, and Levenberg-Marquardt's
            # trust region compares predicted and actual reductions down to that level.
            solver="jacobi",
        )
        self.films = tuple(t.shape for t in targets)

    def images(self, emission, reflectance):
        theta = jnp.concatenate([jnp.ravel(emission), jnp.ravel(reflectance)])
        flat = _images(self.model, theta.astype(jnp.float64))
        cut = np.cumsum([math.prod(f) for f in self.films])[:-1]
        return [x.reshape(f) for x, f in zip(jnp.split(flat, cut), self.films, strict=True)]


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def _images(model, theta):
    return _callback(model, theta, jacobian=False)


@_images.defjvp
def _images_jvp(model, primals, tangents):
    images, J = _callback(model, primals[0], jacobian=True)
    return images, J @ tangents[0]


def _callback(model, theta, *, jacobian: bool):
    m = 3 * sum(len(t) for _, t, _ in model.data)
    out = jax.ShapeDtypeStruct((m,), jnp.float64)
    if jacobian:
        out = (out, jax.ShapeDtypeStruct((m, theta.shape[0]), jnp.float64))
    host = partial(_host_images, model, jacobian=jacobian)
    return jax.pure_callback(host, out, theta, vmap_method="sequential")


def _host_images(model, theta, *, jacobian: bool):
    """The images, flat, and with ``jacobian`` their Jacobian in theta (pixels x 3, p)."""
    theta = np.asarray(theta, dtype=np.float64)
    m = 3 * sum(len(t) for _, t, _ in model.data)
    try:
        if not np.all(np.isfinite(theta)):
            raise DiffradError("a non-finite trial point")
        values, s = model.split(theta)
        # No warm start from the last call's tangents: a pure function of theta, since the
        # optimisers compare the values of nearby points to their last digits.
        model.dB = None
        state = model.solution(values)
        images = np.concatenate(model.images(*state, s)).ravel()
        if not jacobian:
            return images
        # The channels never mix: one tangent per RGB value gives its three columns.
        groups = len(theta) // 3
        T = np.concatenate(model.jvp(theta, np.kron(np.eye(groups), np.ones(3)), state=state), 1)
        J = np.einsum("gpc,cd->pcgd", T, np.eye(3)).reshape(m, len(theta))
        return images, J
    except DiffradError:
        # An optimiser's trial point overflowed or a solve missed its tolerance: answer NaN
        # (raising inside a JAX callback is undefined behaviour); searches back off.
        nan = np.full(m, np.nan)
        return (nan, np.full((m, len(theta)), np.nan)) if jacobian else nan
