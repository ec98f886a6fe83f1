"""Shared fixtures. Every test reads the real sample data from the data root."""

from __future__ import annotations

from pathlib import Path

import pytest

from facegraph.runtime.paths import data_root as _data_root


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = _data_root()
    assert (root / "grid_s1" / "video").is_dir(), f"sample data not found at {root}"
    return root


@pytest.fixture(scope="session")
def grid_s1(data_root) -> Path:
    return data_root / "grid_s1"
