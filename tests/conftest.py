"""Shared test fixtures: the read-only reference folder ``../shared`` beside the checkout."""

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# one thread per pytest-xdist worker (``-n auto``: one worker per core), else at most two
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else max(1, min(2, torch.get_num_threads())))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` (reference data, present in CI); tests that need it skip elsewhere."""
    if not (SHARED / "reference").is_dir():
        pytest.skip(f"reference data not found at {SHARED} (CI provides ../shared beside the checkout)")
    return SHARED


@pytest.fixture(autouse=True)
def compiles_or_fails():
    """A test whose compile failed fails (the run itself went on eagerly, ngvu_torch.compile_cache), naming
    the reason; the process then compiles again, so one compiler error does not turn every later compiled
    test eager."""
    from ngvu_torch import compile_cache

    yield
    reason = compile_cache.failed()
    if reason is not None:
        compile_cache._failed = None
        pytest.fail(f"torch.compile failed and the run fell back to eager: {reason}")
