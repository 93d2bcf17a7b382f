"""The solve on the links of hierarchical radiosity: K = Push L Pull in place of F.

``HierarchicalOperator`` is a ``RadiosityOperator`` whose product F x is K x: pull (each node's
radiosity is the area mean of its patches', level by level up the implicit tree), gather along
the links (one sparse product over all nodes), push (each patch receives what it and every
node above it gathered, level by level down). Jacobi, BiCGSTAB and the tangent and adjoint
solves only call that product, so they all run on the links unchanged. The transpose is
K^T = Pull^T L^T Push^T: sums up the tree, the links reversed, and down the tree scaled by
A_child / A_parent. Each level is one Dr.Jit scatter or gather, so a product costs
O(links + n), with no matrix over the patches.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from .._core._errors import DiffradError, OptionError
from .._formfactors._hierarchy import LinkedFormFactors
from ._operator import RadiosityOperator, _padded, array_types


class HierarchicalOperator(RadiosityOperator):
    """K = Push L Pull of ``LinkedFormFactors`` as a ``RadiosityOperator``."""

    def __init__(self, ff: LinkedFormFactors, *, precision: str = "float64", channels: int = 3):
        self.Float, self.Value, self.UInt32 = array_types(precision, channels)
        self.precision = precision
        self.channels = channels
        self.n = ff.n
        self.system = "stored"
        self.indptr = None  # no CSR: block Gauss-Seidel does not apply
        self.sizes = ff.sizes
        self.total = int(sum(ff.sizes))
        offsets = ff.offsets
        self.offsets = [int(o) for o in offsets]
        recv, send, self._values = _padded(ff.recv, ff.send, ff.values.astype(np.float64))
        self.nnz = len(self._values)
        self.recv = self.UInt32(recv.astype(np.uint32))
        self.send = self.UInt32(send.astype(np.uint32))
        # Each level's place in the vector of all nodes.
        self.node_index = [
            self.UInt32(np.arange(o, o + size, dtype=np.uint32))
            for o, size in zip(self.offsets, ff.sizes, strict=True)
        ]
        # Per level below the top: parent index in the next level, and the pull weight
        # A_node / A_parent (the push of K^T uses the same weights).
        self.up, self._weights = [], []
        for lv in range(len(ff.sizes) - 1):
            parent = ff.parents(lv)
            a = ff.node_area[offsets[lv] : offsets[lv] + ff.sizes[lv]]
            pa = ff.node_area[offsets[lv + 1] : offsets[lv + 1] + ff.sizes[lv + 1]]
            self.up.append(self.UInt32(parent.astype(np.uint32)))
            self._weights.append(a / pa[parent])
        self._upload()

    def _upload(self) -> None:
        """Link values and pull weights in this operator's precision (``with_precision``)."""
        self.vals = self.Float(self._values)
        self.weights = [self.Float(w) for w in self._weights]
        dr.eval(self.recv, self.send, self.vals, self.up, self.weights)

    @property
    def Entry(self):  # noqa: N802 (a type)
        return self.Float

    # -- the batched level operations (vectors of width batch * size) ---------------------

    def _index(self, idx, size: int, batch: int, target: int):
        """Per-lane index ``idx`` (of a width-``size`` level) into a level of width
        ``target``, for ``batch`` stacked vectors."""
        if batch == 1:
            return idx
        lane = dr.arange(self.UInt32, batch * size)
        return dr.gather(self.UInt32, idx, lane % size) + (lane // size) * target

    def _tile(self, values, size: int, batch: int):
        if batch == 1:
            return values
        return dr.gather(self.Float, values, dr.arange(self.UInt32, batch * size) % size)

    def _up(self, x, lv: int, batch: int, weighted: bool):
        """Level lv -> lv + 1: sum over children (times A_child / A_parent if ``weighted``)."""
        size, target = self.sizes[lv], self.sizes[lv + 1]
        y = dr.zeros(self.Value, batch * target)
        value = x * self._tile(self.weights[lv], size, batch) if weighted else x
        dr.scatter_reduce(dr.ReduceOp.Add, y, value, self._index(self.up[lv], size, batch, target))
        return y

    def _down(self, y, lv: int, batch: int, weighted: bool):
        """Level lv + 1 -> lv: each node takes its parent's value (times A_child / A_parent
        if ``weighted``)."""
        size, target = self.sizes[lv], self.sizes[lv + 1]
        v = dr.gather(self.Value, y, self._index(self.up[lv], size, batch, target))
        return v * self._tile(self.weights[lv], size, batch) if weighted else v

    def _global(self, lv: int, batch: int):
        """Index of each lane of level ``lv`` (batch stacked) in the vector of all nodes."""
        if batch == 1:
            return self.node_index[lv]  # an input array: one kernel serves every level
        size = dr.opaque(self.UInt32, self.sizes[lv])
        lane = dr.arange(self.UInt32, batch * self.sizes[lv])
        total = dr.opaque(self.UInt32, self.total)
        return (lane // size) * total + lane % size + dr.opaque(self.UInt32, self.offsets[lv])

    def _links(self, levels, batch: int, transpose: bool):
        """Per-level node values -> per-level sums over links (reversed for ``transpose``)."""
        total = self.total
        nodes = dr.zeros(self.Value, batch * total)
        for lv, v in enumerate(levels):
            dr.scatter(nodes, v, self._global(lv, batch))
        to, frm = (self.send, self.recv) if transpose else (self.recv, self.send)
        m = self.nnz
        if batch == 1:
            idx_to, idx_frm, vals = to, frm, self.vals
        else:
            lane = dr.arange(self.UInt32, batch * m)
            e, b = lane % m, (lane // m) * total
            idx_to = dr.gather(self.UInt32, to, e) + b
            idx_frm = dr.gather(self.UInt32, frm, e) + b
            vals = dr.gather(self.Float, self.vals, e)
        out = dr.zeros(self.Value, batch * total)
        dr.scatter_reduce(
            dr.ReduceOp.Add, out, vals * dr.gather(self.Value, nodes, idx_frm), idx_to
        )
        levels = range(len(self.sizes))
        return [dr.gather(self.Value, out, self._global(lv, batch)) for lv in levels]

    def F(self, x, *, transpose: bool = False, batch: int = 1):  # noqa: N802 (the matrix)
        """K x, or K^T x, for ``batch`` stacked vectors; differentiable in x."""
        if dr.width(x) != batch * self.n:
            raise DiffradError(f"vector of {dr.width(x)} entries: expected {batch * self.n}")
        top = len(self.sizes) - 1
        # Up the tree: Pull (area means) for K, Push^T (sums) for K^T.
        levels = [x]
        for lv in range(top):
            levels.append(self._up(levels[-1], lv, batch, weighted=not transpose))
        gathered = self._links(levels, batch, transpose)
        # Down the tree: Push (sums of ancestors) for K, Pull^T (weighted) for K^T.
        acc = gathered[top]
        for lv in range(top - 1, -1, -1):
            acc = gathered[lv] + self._down(acc, lv, batch, weighted=transpose)
        return acc


# Solvers that need F as a matrix over the patches (its rows, columns or dense form).
MATRIX_SOLVERS = ("gauss-seidel", "southwell", "progressive", "direct", "cg")


def operator_for(ff, *, precision: str = "float64", channels: int = 3, area=None):
    """The Dr.Jit operator of ``ff``: ``RadiosityOperator`` of a CSR F, or
    ``HierarchicalOperator`` of hierarchical links (no symmetrised form: ``area`` refused)."""
    if isinstance(ff, LinkedFormFactors):
        if area is not None:
            raise OptionError("solver", "does not apply to hierarchical form factors", "cg")
        return HierarchicalOperator(ff, precision=precision, channels=channels)
    return RadiosityOperator(ff, precision=precision, channels=channels, area=area)


def check_solver(ff, method: str) -> None:
    """Refuse a solver that needs F as a matrix when ``ff`` is hierarchical links."""
    if isinstance(ff, LinkedFormFactors) and method in MATRIX_SOLVERS:
        raise OptionError(
            "solver", "does not apply to hierarchical form factors (their links are no matrix "
            "over the patches): use auto, jacobi or bicgstab", method,
        )  # fmt: skip
