"""The codec on the real WOMD sample: round-trip error in metres of its agents' futures.

The one real scenario has too few tracks to fit a PCA, so the codec is fitted on synthetic
futures and applied to every track of the scenario, in that track's own frame at the current
step (the frame the features stage uses for the ego). Skipped where the sample is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories

SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "womd_samples" / "motion_data_one_scenario.tfrecord"


def _agent_futures() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(future (n, 80, 2) metres in each agent's frame, valid (n, 80), object_type (n,))``."""
    from womd_curation.proto import scenario_pb2
    from womd_curation.tfrecord import read_records

    record = next(iter(read_records(SAMPLE)))
    sc = scenario_pb2.Scenario()
    sc.ParseFromString(record.data)
    now = sc.current_time_index
    futures, valids, types = [], [], []
    for tr in sc.tracks:
        st = tr.states
        if not st[now].valid:
            continue
        xy = np.array([[s.center_x, s.center_y] for s in st[now + 1 : now + 81]])
        valid = np.array([s.valid for s in st[now + 1 : now + 81]])
        c, s = np.cos(st[now].heading), np.sin(st[now].heading)
        rot = np.array([[c, -s], [s, c]])  # columns: the agent's forward and left axes
        futures.append((xy - [st[now].center_x, st[now].center_y]) @ rot)
        valids.append(valid)
        types.append(tr.object_type)
    return np.stack(futures), np.stack(valids), np.array(types)


@pytest.mark.skipif(not SAMPLE.is_file(), reason=f"real WOMD sample not found at {SAMPLE}")
def test_round_trip_error_on_real_tracks():
    future, valid, types = _agent_futures()
    codec = fit_codec_arrays(smooth_trajectories(20000, seed=41, noise_m=0.02))
    complete = valid.all(1)
    x = future[complete]
    err = np.linalg.norm(codec.reconstruct(x) - x, axis=-1)  # (n, 80)
    moving = np.linalg.norm(x[:, -1], axis=-1) > 5.0
    vehicle = types[complete] == 1
    print(
        f"\nreal sample: {complete.sum()} complete agent futures ({moving.sum()} moving > 5 m); "
        f"round trip mean {err.mean():.4f} m, max {err.max():.3f} m; "
        f"moving vehicles mean {err[moving & vehicle].mean():.4f} m"
    )
    assert complete.sum() >= 10 and (moving & vehicle).sum() >= 1
    # Real futures (jittery, some pedestrians) are out of the synthetic training distribution,
    # so the bound is loose; the values above are what to look at.
    assert err.mean() < 0.5 and err[moving & vehicle].mean() < 0.5
    z = codec.encode(x)
    assert np.isfinite(z).all() and np.allclose(codec.encode(codec.decode(z)), z, atol=1e-9)
