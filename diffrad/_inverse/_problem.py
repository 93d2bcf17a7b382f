"""What every fit shares: the ``FitProblem`` (built once), its unknowns and their starts, the
checks of targets and masks, the one ``FitResult`` of every strategy, and the images of a
fit's values."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from .._render._camera import CameraWeights
from .._render._gather_camera import GatherCamera
from ._model import Solves
from ._shapes import shape_map
from ._unknowns import Block, apply_blocks, emitter_block, light_parts, make_block, scale_lights

DEFAULT_SOLVE_TOL = 1e-10  # relative tolerance of every Dr.Jit solve of a per-shape fit


@dataclass(frozen=True, eq=False)
class FitProblem:
    """What a fit needs and never recomputes: patches, form factors and the pixel weights
    of each sensor (``cameras[k]`` belongs to sensor k)."""

    patches: Patches
    form_factors: FormFactors
    cameras: tuple[CameraWeights, ...]
    # The gathered view of each sensor (``diffrad._render._gather_camera``), or () for the
    # plain view: map fits take their images from it (``cameras`` then hold its flat view).
    gathers: tuple[GatherCamera, ...] = ()
    area_emitters: dict = field(default_factory=dict)  # an area emitter's id -> its shape's

    def with_values(self, result: FitResult) -> FitProblem:
        """The same problem (form factors and cameras shared) with a fit's
        values substituted into the patches: the start of a staged fit."""
        return replace(self, patches=result.apply(self.patches))

    def shape_pixels(self, shape_id: str, *, sensor: int = 0, fraction: float = 0.99):
        """(H, W) bool: pixels of sensor ``sensor`` whose weights (P's row: filter footprint
        and shading) lie at least ``fraction`` on the patches of shape ``shape_id``: a mask
        for fitting that shape's reflectance on its own pixels."""
        indicator = np.zeros((self.patches.n, 3))
        indicator[shape_map(self.patches, [shape_id]).mask] = 1.0
        cam = self.cameras[sensor]
        # P includes the 1 / pi of radiance; the sky seen beside a shape is no part of it.
        share = cam.image(indicator, background=False)[..., 0] * math.pi
        total = cam.image(np.ones((self.patches.n, 3)), background=False)[..., 0] * math.pi
        return share >= fraction * np.maximum(total, np.finfo(float).tiny)


@dataclass(frozen=True)
class FittedValue:
    """One fitted RGB value of one shape: emission E (W/m^2, radiant exitance of the front
    side; the XML radiance is E / pi) or reflectance rho."""

    shape_id: str
    quantity: str  # "emission" or "reflectance"
    value: tuple[float, float, float]
    uncertainty: tuple[float, float, float]  # 1 sigma
    initial: tuple[float, float, float]


@dataclass(frozen=True)
class FitStep:
    """One optimiser step: the loss at the trial point and at the last accepted point, and
    the number of Dr.Jit solves so far."""

    step: int
    loss: float
    loss_accepted: float
    solves: int


# Fields of FitResult that are arrays per block or per target: fit.json gives them per shape.
_ARRAYS = ("blocks", "values", "initial", "uncertainty", "exposure", "exposure_fitted")


@dataclass(frozen=True, eq=False)
class FitResult:
    """What every strategy returns: the fitted values of each block of unknowns
    (``values[b]``: (G_b, 3)) with their 1 sigma and starts, the exposures, how the
    optimiser ended (``status``: "converged", "max_steps", "max_iter" or the optimiser's
    reason) and its history."""

    blocks: tuple[Block, ...]
    values: tuple[np.ndarray, ...]
    initial: tuple[np.ndarray, ...]
    uncertainty: tuple[np.ndarray, ...]
    exposure: np.ndarray  # (K,) per target
    exposure_fitted: np.ndarray  # (K,) bool
    status: str
    solver: str
    iterations: int
    solves: int  # Dr.Jit solves (each batched over its right-hand sides)
    seconds: float
    loss: float  # 0.5 * sum of squared weighted residuals
    residuals: int  # weighted residual entries m (selected pixels x 3)
    residual_variance: float  # s^2 = sum r^2 / (m - p)
    relative_error: float  # sum w (model - t)^2 / sum w t^2
    history: tuple[FitStep, ...]
    uncertainty_kind: str = "gauss-newton"  # or "marginal", "conditional", "none"
    solve_iterations: int = 0
    evaluations: int = 0
    prior: str = "none"
    prior_weight: float = 0.0
    prior_chosen: bool = False  # by hold-out validation (else given)
    prior_path: tuple[dict, ...] = ()  # lambda, training and held-out error per stage
    notes: tuple[str, ...] = ()

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    @property
    def residual_rms(self) -> float:
        return math.sqrt(2.0 * self.loss / max(self.residuals, 1))

    @property
    def parameters(self) -> tuple[FittedValue, ...]:
        """The per-shape values (maps are in ``values``)."""
        return tuple(
            FittedValue(sid, b.quantity, *(tuple(map(float, a[k])) for a in (x, s, x0)))
            for b, x, s, x0 in zip(self.blocks, self.values, self.uncertainty, self.initial,
                                   strict=True) if not b.per_patch
            for k, sid in enumerate(b.shape_ids)
        )  # fmt: skip

    def _get(self, quantity: str, shape_id: str) -> np.ndarray:
        for p in self.parameters:
            if p.quantity == quantity and p.shape_id == shape_id:
                return np.array(p.value)
        raise DiffradError(f"shape {shape_id!r}: its {quantity} was not fitted")

    def emission(self, shape_id: str) -> np.ndarray:
        return self._get("emission", shape_id)

    def reflectance(self, shape_id: str) -> np.ndarray:
        return self._get("reflectance", shape_id)

    def emitter(self, emitter_id: str) -> np.ndarray:
        return self._get("emitter", emitter_id)

    def apply(self, patches: Patches) -> Patches:
        """``patches`` with the fitted emission, reflectance and emitters' direct light."""
        E, rho = apply_blocks(patches, self.blocks, self.values)
        out = replace(patches, emission=E, reflectance=rho)
        for b, x in zip(self.blocks, self.values, strict=True):
            if b.quantity == "emitter":
                out = scale_lights(out, b, x)
        return out

    def sky(self, patches: Patches) -> np.ndarray | None:
        """The fitted strength (3,) of the scene's one environment, or None if not fitted:
        the factor on the sky the cameras see."""
        for b, x in zip(self.blocks, self.values, strict=True):
            sky = light_parts(patches, b)[2] if b.quantity == "emitter" else np.zeros(0, bool)
            if sky.any():
                return x[sky][0]
        return None

    def shape_totals(self, patches: Patches) -> list[dict]:
        """Per fitted shape: emitted power sum E A (W, RGB) or mean reflectance, fitted and
        initial."""
        out = []
        for b, x, x0 in zip(self.blocks, self.values, self.initial, strict=True):
            for k, sid in enumerate(b.shape_ids if b.quantity != "emitter" else ()):
                g = b.group_shape == k
                a = b.group_area[g]
                w = a[:, None] if b.quantity == "emission" else a[:, None] / a.sum()
                key = "power" if b.quantity == "emission" else "mean"
                out.append({"shape": sid, "quantity": b.label, "unknowns": int(3 * g.sum()),
                            "area": float(a.sum()), key: [float(v) for v in (w * x[g]).sum(0)],
                            "initial": [float(v) for v in (w * x0[g]).sum(0)]})  # fmt: skip
        return out

    def report(self, patches: Patches) -> dict:
        """fit.json's account of the fit (``dataclasses.asdict`` of its scalars and history,
        the per-shape values and totals)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _ARRAYS}
        out["history"] = [asdict(h) for h in self.history]
        out["prior_path"] = list(self.prior_path)
        out["notes"] = list(self.notes)
        out["residual_rms"] = self.residual_rms
        out["prior_weight_rule"] = "hold-out validation" if self.prior_chosen else "given"
        # A tied group (a sunsky's part: one value for all channels) is one unknown, not 3.
        tied = sum(int(b.scalar.sum()) for b in self.blocks if b.scalar is not None)
        channels = sum(3 * b.groups for b in self.blocks) - 2 * tied
        out["unknowns"] = int(channels + self.exposure_fitted.sum())
        out["exposure"] = [float(s) for s in self.exposure]
        out["exposure_fitted"] = [bool(f) for f in self.exposure_fitted]
        out["parameters"] = [{"shape": p.shape_id} | asdict(p) for p in self.parameters]
        for p in out["parameters"]:
            del p["shape_id"]
        out["shapes"] = self.shape_totals(patches)
        return out


def unknowns(
    problem: FitProblem,
    *,
    emission=(),
    reflectance=(),
    emission_maps=(),
    reflectance_maps=(),
    emitters=(),
    initial_emission=None,
    initial_reflectance=None,
    scalars: bool = False,
):
    """(blocks, their starts (G, 3)) of a fit: per-shape values, maps (shape ids, or a mapping
    of shape id to a texel grid (columns, rows) or None) and emitters' strengths, in that
    order by quantity. Starts: the scene's values (area means per group; strengths 1), or
    ``initial_*`` (shape id: RGB) for the shapes given. ``scalars``: the strategy fits
    groups of one value for all channels (a sunsky's parts), else they are refused."""
    patches, area, emitters = problem.patches, problem.area_emitters, tuple(emitters)
    specs = [
        ("emission", emission, False),
        ("emission", emission_maps, True),
        ("reflectance", reflectance, False),
        ("reflectance", reflectance_maps, True),
    ]
    blocks = tuple(
        make_block(patches, q, ids, per_patch=pp, grids=ids if isinstance(ids, Mapping) else None)
        for q, ids, pp in specs
        if len(tuple(ids))
    ) + ((emitter_block(patches, emitters, area, cameras=problem.cameras),) if emitters else ())
    one = [b.shape_ids[g] for b in blocks if b.scalar is not None for g in np.flatnonzero(b.scalar)]
    if one and not scalars:
        raise DiffradError(
            f"--fit emitter:{one[0]}: a sunsky's sun and sky are one number each (the XML's "
            "sun_scale, sky_scale), which variable projection fits: per-shape values beside "
            "them, exposures fixed, no final gather"
        )
    if not blocks:
        raise DiffradError("nothing to fit: give shape ids (values or maps) or emitter ids")
    initial = []
    for q, given in (("emission", initial_emission), ("reflectance", initial_reflectance)):
        seen = [s for b in blocks if b.quantity == q for s in b.shape_ids]
        seen += [area[i] for i in emitters if q == "emission" and i in area]
        twice = sorted({s for s in seen if seen.count(s) > 1})
        if twice:
            what = "a value, a map or its emitter's"
            raise DiffradError(f"the {q} of {', '.join(twice)} is fitted twice ({what})")
        unknown = sorted(set(given or {}) - set(seen))
        if unknown:
            raise DiffradError(f"initial {q} given for shape(s) not fitted: {', '.join(unknown)}")
    for b in blocks:
        if b.quantity == "emitter":  # strengths start as the scene gives them
            initial.append(np.ones((b.groups, 3)))
            continue
        emission = b.quantity == "emission"
        if emission and not len(b.entry_patch):
            raise DiffradError(f"shapes {', '.join(b.shape_ids)} have no front-side patches")
        x = b.mean(patches.emission if emission else patches.reflectance, patches)
        for sid, v in ((initial_emission if emission else initial_reflectance) or {}).items():
            if sid in b.shape_ids:
                x[b.group_shape == b.shape_ids.index(sid)] = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(x)) or np.any(x < 0):
            raise DiffradError(f"initial {b.quantity} must be finite and >= 0")
        initial.append(x)
    return blocks, initial


def _films(problem) -> list[tuple[int, int]]:
    """(height, width) per sensor: of a ``FitProblem``'s cameras, or as given."""
    return [c.shape for c in problem.cameras] if isinstance(problem, FitProblem) else problem


def check_targets(problem, targets, *, names=None) -> list[np.ndarray]:
    """The targets, one (H, W, 3) float64 image per sensor of ``problem`` (a ``FitProblem``,
    or the sensors' (height, width)); ``names`` label them in errors (default: target k)."""
    if isinstance(targets, np.ndarray) and targets.ndim == 3:
        targets = [targets]
    targets, films = list(targets), _films(problem)
    if len(targets) != len(films):
        raise DiffradError(
            f"{len(targets)} target image(s) for {len(films)} sensor(s): give one target per "
            "sensor, in the scene's sensor order"
        )
    out = []
    for i, (t, (h, w)) in enumerate(zip(targets, films, strict=True)):
        t, name = np.asarray(t, dtype=np.float64), names[i] if names else f"target {i}"
        if t.ndim != 3 or t.shape[2] != 3:
            raise DiffradError(f"{name}: shape {t.shape}, expected (height, width, 3)")
        if t.shape[:2] != (h, w):
            raise DiffradError(f"{name} is {t.shape[1]}x{t.shape[0]}, sensor {i} renders {w}x{h}")
        bad = int(np.count_nonzero(~np.isfinite(t)))
        if bad:
            raise DiffradError(f"{name}: {bad} NaN or inf pixel value(s)")
        out.append(t)
    return out


def check_masks(problem, mask, *, names=None) -> list[np.ndarray]:
    """The pixel weights, one (H, W) image per sensor (``check_targets``' ``problem`` and
    ``names``): None (all 1), one mask for all sensors, or one per sensor."""
    films = _films(problem)
    if mask is None:
        return [np.ones(f) for f in films]
    masks = [mask] if isinstance(mask, np.ndarray) else list(mask)
    if len(masks) == 1:  # one mask for all sensors
        masks, names = masks * len(films), (names or [None])[:1] * len(films)
    if len(masks) != len(films):
        raise DiffradError(f"{len(masks)} masks for {len(films)} sensor(s)")
    out = []
    for i, (m, (h, w)) in enumerate(zip(masks, films, strict=True)):
        m, name = np.asarray(m, dtype=np.float64), (names and names[i]) or f"mask {i}"
        if m.ndim == 3:
            m = m.mean(axis=2)
        if m.shape != (h, w):
            size = f"{m.shape[1]}x{m.shape[0]}" if m.ndim == 2 else str(m.shape)
            raise DiffradError(f"{name} is {size}: the film is {w}x{h} (sensor {i})")
        if not np.all(np.isfinite(m)) or m.min() < 0:
            raise DiffradError(f"{name}: weights must be finite and >= 0")
        out.append(m)
    if not any(np.any(m > 0) for m in out):
        raise DiffradError("the mask excludes every pixel")
    return out


def glossy_free_masks(problem: FitProblem) -> list[np.ndarray]:
    """Per sensor, (H, W): 1 where no camera sample of the pixel shows a patch of a split
    (glossy) shape, directly or through specular objects, else 0. The fit's camera models
    show a split patch's diffuse lobe only, not what its coating reflects (on the living
    room's floor, most of what the path tracer shows there), so a fit to path-traced or
    real images leaves those pixels out (``diffrad fit --skip-glossy``)."""
    patches = problem.patches
    split = np.isin(patches.shape, [k for k, _ in patches.glossy]).astype(np.float64)
    s = np.repeat(split[:, None], 3, axis=1)
    return [(cam.image(s, background=False).max(axis=2) <= 0).astype(np.float64)
            for cam in problem.cameras]  # fmt: skip


def patch_images(problem: FitProblem, patches: Patches, *, solve_tol: float,
                 method: str = "jacobi", exposure=None, sky=None):  # fmt: skip
    """(radiosity (n, 3), [image per sensor, times its ``exposure``]) of ``patches``' values
    on the problem's form factors and cameras, solved in float64."""
    solve = Solves(problem.form_factors, tol=solve_tol, method=method, check=False)
    radiosity = solve(patches.source, patches.reflectance)
    scales = np.ones(len(problem.cameras)) if exposure is None else exposure
    if problem.gathers:  # the gathered view of the fit's own camera model
        E, rho, H = patches.emission, patches.reflectance, patches.irradiance
        return radiosity, [s * g.image(E, rho, radiosity, H)
                           for g, s in zip(problem.gathers, scales, strict=True)]  # fmt: skip
    sky = 1.0 if sky is None else sky  # the sky the cameras see, as its emitter's strength
    return radiosity, [
        s * (cam.image(radiosity, background=False) + (0.0 if cam.background is None
                                                       else sky * cam.background))
        for cam, s in zip(problem.cameras, scales, strict=True)
    ]  # fmt: skip


def model_images(problem: FitProblem, result: FitResult, *, solve_tol: float = DEFAULT_SOLVE_TOL):
    """(radiosity (n, 3), [image per sensor, exposure applied]) of a fit's values in its own
    camera model (gathered where the problem has gather cameras), in float64 (BiCGSTAB: ~5x
    fewer products than Jacobi at this tolerance on the Cornell box)."""
    return patch_images(
        problem,
        result.apply(problem.patches),
        solve_tol=solve_tol,
        method="bicgstab",
        exposure=result.exposure,
        sky=result.sky(problem.patches),
    )
