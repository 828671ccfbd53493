"""Shared test fixtures: the read-only reference folder ``../shared`` beside the checkout."""

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# one thread per pytest-xdist worker (``-n auto``: one worker per core), else at most two
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else max(1, min(2, torch.get_num_threads())))

# The heaviest test files, heaviest first (seconds of one worker in a cold CI run on the 2-core CPU: paced 480,
# notebooks 330, synapse 290, unit 270, arterial physics 260, vascular 220, coupled 160; the rest < 110 s each).
# ``--dist loadfile`` (pyproject.toml) hands whole files to the workers in collection order, so these go out
# first and the light files fill in at the end: the longest-processing-time rule, which keeps one worker from
# starting a 5-min file when the other is nearly done.
HEAVY_FIRST = ("test_paced.py", "test_notebooks.py", "test_synapse.py", "test_unit.py", "test_arterial_physics.py",
               "test_vascular.py", "test_coupled.py", "test_api.py", "test_vascular_validation.py",
               "test_speed_workers.py", "test_ensemble_compiled.py", "test_ensemble_unit.py")


def pytest_collection_modifyitems(items):
    """Collection order: the files of :data:`HEAVY_FIRST` in that order, then the others as collected (a stable
    sort: every file's tests keep their order, so module fixtures are set up once per worker)."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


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
