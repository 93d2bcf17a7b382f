"""Test fixtures. The variant is chosen here, never on import: DIFFRAD_TEST_VARIANT picks it
(default llvm_ad_rgb; cuda_ad_rgb on a GPU machine runs the same tests)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import diffrad

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Keep the form-factor cache of test runs out of the user's cache directory."""
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="session", autouse=True)
def variant() -> str:
    return diffrad.set_variant(os.environ.get("DIFFRAD_TEST_VARIANT", "llvm_ad_rgb"))


@pytest.fixture(scope="session")
def cornell_path() -> str:
    return str(SCENES / "cornell_box.xml")


@pytest.fixture(scope="module")
def two_workers():
    """A local Dask cluster of two worker processes, for one test module (stopped after it)."""
    from diffrad._core._cluster import cluster_client

    with cluster_client(workers=2) as client:
        client.wait_for_workers(2, timeout=60)
        yield client
