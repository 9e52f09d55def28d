"""Shared fixtures. Real data comes from ``LBDU_DATA`` (default ``../shared/data``).

Under CI (``CI=true``) a test that needs the data fails when it is missing;
elsewhere it is skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# One torch thread: the suite's tensors are small, and on a 2-core CI box torch's
# default pool oversubscribes the cores (measured 10-50x slower diagnose tests).
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("LBDU_DATA", ROOT.parent / "shared" / "data"))


def _need(path: Path) -> Path:
    if not path.exists():
        msg = f"real data missing: {path} (set LBDU_DATA)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def data_root() -> Path:
    return _need(DATA / "README.md").parent


@pytest.fixture(scope="session")
def euroc_root(data_root: Path) -> Path:
    return _need(data_root / "euroc")


@pytest.fixture(scope="session")
def tumvi_root(data_root: Path) -> Path:
    return _need(data_root / "tumvi")
