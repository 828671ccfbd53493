"""Shared test fixtures: the read-only reference folder ``../shared`` beside the checkout."""

from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` (reference data, present in CI); tests that need it skip elsewhere."""
    if not (SHARED / "reference").is_dir():
        pytest.skip(f"reference data not found at {SHARED} (CI provides ../shared beside the checkout)")
    return SHARED
