"""Image error metrics between a test image and a reference."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ._atomic import atomic_file
from ._errors import DiffradError

# Relative MSE of Rousselle et al. 2011: mean((x - y)^2 / (y^2 + eps)). eps keeps dark
# pixels from dominating; 1e-2 is the value the project's accuracy targets are stated in.
REL_EPSILON = 1e-2


@dataclass(frozen=True)
class ImageError:
    relative_mse: float
    rmse: float
    mean_relative_error: float
    epsilon: float
    pixels: int

    def as_dict(self) -> dict:
        return asdict(self)


def compare_images(
    test: np.ndarray, reference: np.ndarray, *, epsilon: float = REL_EPSILON
) -> ImageError:
    """relative MSE = mean((x-y)^2/(y^2+eps)); mean relative error = mean(|x-y|/(|y|+eps))."""
    if test.shape != reference.shape:
        raise DiffradError(f"image shapes differ: {test.shape} vs reference {reference.shape}")
    for name, img in (("test", test), ("reference", reference)):
        if not np.all(np.isfinite(img)):
            raise DiffradError(f"{name} image has NaN or inf pixels")
    x = test.astype(np.float64)
    y = reference.astype(np.float64)
    d = x - y
    return ImageError(
        relative_mse=float(np.mean(d**2 / (y**2 + epsilon))),
        rmse=float(np.sqrt(np.mean(d**2))),
        mean_relative_error=float(np.mean(np.abs(d) / (np.abs(y) + epsilon))),
        epsilon=epsilon,
        pixels=int(x.shape[0] * x.shape[1]),
    )


def error_image(
    test: np.ndarray, reference: np.ndarray, *, epsilon: float = REL_EPSILON
) -> np.ndarray:
    """Per-pixel relative squared error, averaged over channels: (H, W)."""
    d = test.astype(np.float64) - reference
    return np.mean(d**2 / (reference.astype(np.float64) ** 2 + epsilon), axis=-1)


def write_error_png(path: str, err: np.ndarray, *, vmax: float | None = None) -> None:
    """False-colour error image with a colour bar (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vmax = vmax or max(float(np.percentile(err, 99)), 1e-12)
    fig, ax = plt.subplots(figsize=(4, 3.4), dpi=100)
    im = ax.imshow(err, cmap="inferno", vmin=0.0, vmax=vmax)
    ax.set_axis_off()
    ax.set_title("relative squared error")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
