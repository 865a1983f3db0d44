"""Sample figures: PNGs are written and hold a drawn image."""

from __future__ import annotations

import numpy as np
import torch
from matplotlib.image import imread

from features import FeatureConfig, empty_sample, extract_sample
from features.plot import plot_samples
from test_features_util import (LANE, lane_points, make_scenario, make_signals, moving_track,
                                track)
from womd_curation import ObjectType


def test_plot_samples(tmp_path):
    scn = make_scenario(
        [moving_track(0, 0, 0.0, 6.0), track(10, -3.2, 0.0), track(20, 0.2, 0.0),
         track(5, -6, 0.0, otype=ObjectType.PEDESTRIAN), moving_track(-8, 3.5, np.pi, 4.0)],
        [(LANE, 2, lane_points(-50, 0, 80, 0), 1), (LANE, 2, lane_points(80, 3.5, -50, 3.5), 2)],
        make_signals([(10, 1, 4)]))
    smp = extract_sample(scn, 0, FeatureConfig())
    as_tensors = {k: torch.from_numpy(v) for k, v in smp.items()}
    paths = plot_samples([smp, as_tensors, empty_sample(FeatureConfig())], tmp_path / "figs",
                         titles=["same", "same", "empty"])
    assert [p.name for p in paths] == ["sample_000.png", "sample_001.png", "sample_002.png"]
    img = imread(paths[0])
    assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank canvas
    np.testing.assert_array_equal(imread(paths[0]), imread(paths[1]))
