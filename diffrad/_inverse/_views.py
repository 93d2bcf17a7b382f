"""What one target's pixels see of a solution, and the pullback of a residual: the camera
model of a map fit (``_mapfit``), plain or gathered.

Both take the emission E, reflectance rho and solution B (n, 3) and give the model image
over the target's selected pixels (each row times sqrt of its weight); ``pull(r)`` gives the
parts of d(r . image) by E, rho and B. The fit sends the B part through the adjoint solve.

- ``PlainView``: image = P B + bg (``diffrad._render._camera``), so only B has a part.
- ``GatherView``: image = W L + bg with L_g = E_i(g) + rho_i(g) (G_g [B; E] + D_g E + H_i(g))
  (``diffrad._render._gather_camera``): E and rho have direct parts too.

A residual of k probes is (pixels, 3 k), channels innermost; so are the parts.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .._render._gather_camera import GatherCamera
from ._fit import PixelMap, pixel_system


def _rows(weight):
    w = weight.ravel()
    sel = np.flatnonzero(w > 0)
    return sel, np.sqrt(w[sel])


def _tile(a: np.ndarray, k: int) -> np.ndarray:
    """(m, 3) -> (m, 3 k), channels innermost (k probes of the same values)."""
    return a if k == 1 else np.tile(a, (1, k))


class PlainView:
    """image = P B + bg over the selected pixels."""

    def __init__(self, cam, target, weight, n: int):
        self.P, self.bg, self.target = pixel_system(cam, target, weight, n)

    def image(self, E, rho, B):
        return self.P @ B + self.bg

    def pull(self, r, rho):
        """(dE, drho, dB) of r . image; None where the image does not depend on it."""
        return None, None, self.P.rmatmul(r)


class GatherView:
    """image = W L + bg over the selected pixels (module docstring)."""

    def __init__(self, gc: GatherCamera, target, weight, n: int, H: np.ndarray | None):
        sel, sw = _rows(weight)
        scale = sp.diags(sw)
        self.W = PixelMap([scale @ m[sel] for m in gc.weight])
        self.gc = gc
        self.G = PixelMap(list(gc.gather))  # its transpose, for the pullback
        self.D, self.emitters = gc.direct, gc.emitters
        self.gp = gc.group_patch
        groups = len(self.gp)
        self.S = sp.csr_matrix((np.ones(groups), (self.gp, np.arange(groups))), shape=(n, groups))
        self.n = n
        self.H = H
        self.bg = np.zeros((len(sel), 3))
        if gc.background is not None:
            self.bg = gc.background.reshape(-1, 3)[sel] * sw[:, None]
        self.target = target.reshape(-1, 3)[sel] * sw[:, None]
        self._refl = None

    def image(self, E, rho, B):
        self._refl = refl = self.gc.reflected(B, E, self.H)  # (G, 3): G X + D E + H
        return self.W @ (E[self.gp] + rho[self.gp] * refl) + self.bg

    def pull(self, r, rho):
        """(dE, drho, dB) of r . image at the last ``image``'s E and B."""
        k = r.shape[1] // 3
        u = self.W.rmatmul(r)  # (G, 3 k): d(r . image) / dL
        v = u * _tile(rho[self.gp], k)  # ... / d(G X)
        dX = self.G.rmatmul(v)  # (2 n, 3 k)
        dE = self.S @ u + dX[self.n :]
        if self.D is not None:
            dE[self.emitters] += self.D.T @ v
        drho = self.S @ (u * _tile(self._refl, k))
        return dE, drho, dX[: self.n]


def views(problem, targets, masks, H):
    """One view per target: gathered where the problem has gather cameras, else plain."""
    n = problem.patches.n
    if problem.gathers:
        return [
            GatherView(g, t, m, n, H)
            for g, t, m in zip(problem.gathers, targets, masks, strict=True)
        ]
    return [PlainView(c, t, m, n) for c, t, m in zip(problem.cameras, targets, masks, strict=True)]


def full_image(problem, k: int, E, rho, B, H):
    """(H, W, 3) model image of sensor k: the gathered view where the problem has one."""
    if problem.gathers:
        return problem.gathers[k].image(E, rho, B, H)
    return problem.cameras[k].image(B)
