"""``diffrad compare``: the error of an image against a reference."""

from __future__ import annotations

import json
import os

from .._core._compare import compare_images, error_image, write_error_png
from .._core._errors import DiffradError
from .._core._imageio import read_exr
from ._common import confirm_overwrite
from ._outputs import check_writable_file


def add_parser(sub) -> None:
    p = sub.add_parser(
        "compare",
        help="error of an image against a reference",
        description="Relative MSE mean((a-b)^2/(b^2+eps)) with eps=1e-2, RMSE and mean "
        "relative error mean(|a-b|/(|b|+eps)) of A against the reference B.",
    )
    p.add_argument("a", metavar="A.exr", help="test image")
    p.add_argument("b", metavar="B.exr", help="reference image")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--error-image", metavar="FILE.png", help="write a false-colour error image")
    p.add_argument("--overwrite", action="store_true", help="replace an existing error image")


def run(args) -> int:
    if args.error_image:
        confirm_overwrite([args.error_image], args.overwrite)
        check_writable_file(args.error_image, "--error-image")
    a, b = read_exr(args.a), read_exr(args.b)
    if a.shape != b.shape:
        raise DiffradError(
            f"{args.a} is {a.shape[1]}x{a.shape[0]}, {args.b} is {b.shape[1]}x{b.shape[0]}"
        )
    err = compare_images(a, b)
    if args.error_image:
        os.makedirs(os.path.dirname(args.error_image) or ".", exist_ok=True)
        write_error_png(args.error_image, error_image(a, b))
    if args.json:
        print(json.dumps(err.as_dict()))
    else:
        print(
            f"relative MSE {err.relative_mse:.4e} (eps {err.epsilon:g}), RMSE {err.rmse:.4e}, "
            f"mean relative error {err.mean_relative_error:.4e}"
        )
    return 0
