"""Shared fixtures: the real WOMD sample (skipped where absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_SAMPLE = REPO.parent / "shared" / "womd_samples" / "motion_data_one_scenario.tfrecord"


@pytest.fixture(scope="session")
def real_sample_path() -> Path:
    if not REAL_SAMPLE.is_file():
        pytest.skip(f"real WOMD sample not found at {REAL_SAMPLE} (see shared/womd_samples/README.md)")
    return REAL_SAMPLE


@pytest.fixture(scope="session")
def real_record_bytes(real_sample_path: Path) -> bytes:
    from womd_curation.tfrecord import read_records

    (record,) = list(read_records(real_sample_path))
    return record.data


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: one intra-op thread is several times faster than two on a busy 2-core
    machine, and keeps float reductions in one order."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
