"""``diffrad form-factors``: the shape-level form-factor matrix of a scene."""

from __future__ import annotations

import json

from .._core._variant import set_variant
from .._formfactors._compute import compute_form_factors
from .._patches._mesh import make_patches
from .._pipeline._presets import quality
from .._scene._load import load_scene
from ._cluster import (
    add_cluster_options,
    check_cluster_method,
    cluster_client_from_args,
    cluster_run,
)
from ._common import (
    add_max_bounces,
    add_run_options,
    add_scene_options,
    apply_budget,
    apply_quality,
    form_factor_options,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "form-factors",
        help="shape-level form-factor matrix",
        description="Print F_GH = (1/A_G) sum_{i in G} A_i sum_{j in H} F_ij for all shapes "
        "G, H. Works on scenes without emitters or sensors.",
    )
    p.add_argument("scene", help="Mitsuba 3 XML scene file")
    add_scene_options(p)
    add_max_bounces(p)
    add_run_options(p)
    add_cluster_options(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args) -> int:
    set_variant(args.variant)
    load_max_edge, edge_fraction = args.max_edge, quality(args.quality).edge_fraction
    with cluster_client_from_args(args) as client:
        cluster = cluster_run(client, args, load_max_edge=load_max_edge,
                              edge_fraction=edge_fraction)  # fmt: skip
        scene = load_scene(args.scene, max_edge=load_max_edge, edge_fraction=edge_fraction,
                           approximate_bsdf=args.approximate_bsdf)  # fmt: skip
        apply_quality(args, scene)
        patches = make_patches(scene, max_edge=args.max_edge, budget=args.patches)
        apply_budget(args, patches)
        method, ff_options = form_factor_options(args)
        check_cluster_method(cluster, args, method)
        ff = compute_form_factors(patches, method=method, show_progress=not args.quiet,
                                  cluster=cluster, **ff_options)  # fmt: skip
    matrix = ff.grouped(patches)
    ids = list(patches.shape_ids)
    if args.json:
        print(
            json.dumps(
                {
                    "groups": ids,
                    "matrix": matrix.tolist(),
                    "row_sums": matrix.sum(axis=1).tolist(),
                    "patches": patches.n,
                    "method": ff.method,
                    **ff.options,
                }
            )
        )
        return 0
    width = max(8, *(len(i) for i in ids))
    print(" " * width + "".join(f"{i[:10]:>11s}" for i in ids))
    for i, row in zip(ids, matrix, strict=True):
        print(f"{i:<{width}s}" + "".join(f"{v:11.5f}" for v in row))
    return 0
