"""Tests for models.metrics: displacement metrics, WOMD-style metrics, summarise, CV baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.baselines import constant_velocity, constant_velocity_from_history
from models.metrics import (
    WOMD_2HZ_INDICES,
    WOMD_MEASUREMENT_INDICES,
    WOMD_MISS_THRESHOLDS,
    displacement_metrics,
    heading_aligned_errors,
    speed_scale,
    spread_metrics,
    summarise,
    womd_metrics,
)

T = 80
HIGH_SPEED = 12.0  # > 11 m/s: scale 1.0
LOW_SPEED = 1.0  # < 1.4 m/s: scale 0.5


def straight_gt(b: int = 1, speed: float = HIGH_SPEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth driving along +x at `speed`: gt (b, 80, 2), valid (b, 80), heading (b, 80) = 0."""
    t = (np.arange(T) + 1) * 0.1
    gt = np.zeros((b, T, 2))
    gt[:, :, 0] = speed * t
    return gt, np.ones((b, T), dtype=bool), np.zeros((b, T))


def replicate(gt: np.ndarray, k: int) -> np.ndarray:
    """(B, T, 2) -> (B, K, T, 2) copies."""
    return np.repeat(gt[:, None], k, axis=1).copy()


def womd_at_3s(dx: float, dy: float, speed: float, heading: float = 0.0) -> float:
    """miss_3s for one sample, one prediction offset by (dx, dy) at every step."""
    gt, valid, hd = straight_gt()
    hd[:] = heading
    pred = replicate(gt, 1)
    pred[..., 0] += dx
    pred[..., 1] += dy
    return float(womd_metrics(pred, gt, valid, hd, np.array([speed]))["miss_3s"][0])


# ----------------------------------------------------------------- displacement_metrics


def test_constants() -> None:
    assert WOMD_2HZ_INDICES.tolist() == list(range(4, 80, 5))
    assert len(WOMD_2HZ_INDICES) == 16
    assert (WOMD_2HZ_INDICES + 11).tolist() == list(range(15, 91, 5))  # track steps
    assert WOMD_MEASUREMENT_INDICES == {"3s": 29, "5s": 49, "8s": 79}
    assert WOMD_MISS_THRESHOLDS == {"3s": (1.0, 2.0), "5s": (1.8, 3.6), "8s": (3.0, 6.0)}


def test_perfect_prediction_is_zero_everywhere() -> None:
    gt, valid, hd = straight_gt(b=3)
    pred = replicate(gt, 6)
    d = displacement_metrics(pred, gt, valid)
    np.testing.assert_array_equal(d["min_ade"], 0.0)
    np.testing.assert_array_equal(d["min_fde"], 0.0)
    np.testing.assert_array_equal(d["miss"], 0.0)
    w = womd_metrics(pred, gt, valid, hd, np.full(3, HIGH_SPEED))
    assert set(w) == {f"{m}_{t}" for m in ("min_ade", "min_fde", "miss") for t in ("3s", "5s", "8s")}
    for key, v in w.items():
        assert v.shape == (3,)
        np.testing.assert_array_equal(v, 0.0, err_msg=key)


def test_constant_unit_offset_gives_one() -> None:
    gt, valid, hd = straight_gt(b=2)
    pred = replicate(gt, 1)
    pred[..., 1] += 1.0
    d = displacement_metrics(pred, gt, valid)
    np.testing.assert_array_equal(d["min_ade"], 1.0)
    np.testing.assert_array_equal(d["min_fde"], 1.0)
    np.testing.assert_array_equal(d["miss"], 0.0)
    w = womd_metrics(pred, gt, valid, hd, np.full(2, HIGH_SPEED))
    for t in ("3s", "5s", "8s"):
        np.testing.assert_array_equal(w[f"min_ade_{t}"], 1.0)
        np.testing.assert_array_equal(w[f"min_fde_{t}"], 1.0)


def test_min_over_k_picks_best_sample() -> None:
    gt, valid, _ = straight_gt(b=2)
    pred = replicate(gt, 3)
    pred[:, 0, :, 0] += 5.0
    pred[:, 1, :, 0] += 0.5  # best for sample 0
    pred[:, 2, :, 0] += 3.0
    pred[1, 2, :, 0] = gt[1, :, 0] - 0.25  # best for sample 1
    d = displacement_metrics(pred, gt, valid, miss_threshold_m=0.4)
    np.testing.assert_allclose(d["min_ade"], [0.5, 0.25])
    np.testing.assert_allclose(d["min_fde"], [0.5, 0.25])
    np.testing.assert_array_equal(d["best_k_ade"], [1, 2])
    assert d["best_k_ade"].dtype.kind == "i"
    np.testing.assert_array_equal(d["miss"], [1.0, 0.0])


def test_ade_and_fde_can_come_from_different_samples() -> None:
    gt, valid, _ = straight_gt()
    pred = replicate(gt, 2)
    pred[0, 0, :, 1] += 1.0  # ADE 1, FDE 1
    pred[0, 1, -1, 1] += 10.0  # only last step wrong: ADE 10/80, FDE 10
    pred[0, 0, -1, 1] = gt[0, -1, 1]  # k=0 exact at the end: FDE 0
    d = displacement_metrics(pred, gt, valid)
    assert d["min_ade"][0] == pytest.approx(10 / 80)
    assert d["best_k_ade"][0] == 1
    assert d["min_fde"][0] == 0.0


def test_invalid_steps_are_skipped() -> None:
    gt, valid, hd = straight_gt()
    pred = replicate(gt, 1)
    pred[..., 1] += 1.0
    valid[0, [4, 10, 29, 50]] = False
    pred[0, 0, [4, 10, 29, 50], 1] += 1e6  # huge error on invalid steps only
    gt[0, 50] = np.nan  # garbage under an invalid step must not leak either
    d = displacement_metrics(pred, gt, valid)
    assert d["min_ade"][0] == 1.0
    assert d["min_fde"][0] == 1.0
    w = womd_metrics(pred, gt, valid, hd, np.array([HIGH_SPEED]))
    assert w["min_ade_3s"][0] == 1.0
    assert w["min_ade_8s"][0] == 1.0
    assert math.isnan(w["min_fde_3s"][0]) and math.isnan(w["miss_3s"][0])  # index 29 invalid
    assert w["min_fde_5s"][0] == 1.0 and w["miss_5s"][0] == 0.0


def test_invalid_final_step_gives_nan_fde_and_is_excluded_from_counts() -> None:
    gt, valid, hd = straight_gt(b=3)
    pred = replicate(gt, 2)
    pred[0, :, :, 0] += 1.0
    pred[1, :, :, 0] += 3.0
    pred[2, :, :, 0] += 5.0
    valid[2, -1] = False
    d = displacement_metrics(pred, gt, valid)
    np.testing.assert_array_equal(d["min_ade"], [1.0, 3.0, 5.0])  # still in minADE
    assert math.isnan(d["min_fde"][2]) and math.isnan(d["miss"][2])
    np.testing.assert_array_equal(d["min_fde"][:2], [1.0, 3.0])
    np.testing.assert_array_equal(d["miss"][:2], [0.0, 1.0])

    s = summarise(d)
    assert s["n"] == 3
    assert s["n_min_ade"] == 3 and s["min_ade"] == pytest.approx(3.0)
    assert s["n_min_fde"] == 2 and s["min_fde"] == pytest.approx(2.0)
    assert s["n_miss"] == 2 and s["miss"] == pytest.approx(0.5)
    assert "best_k_ade" not in s  # an index, not averaged

    w = womd_metrics(pred, gt, valid, hd, np.full(3, HIGH_SPEED))
    assert math.isnan(w["min_fde_8s"][2]) and math.isnan(w["miss_8s"][2])
    assert w["min_ade_8s"][2] == 5.0
    sw = summarise(w)
    assert sw["n_min_fde_8s"] == 2 and sw["n_miss_8s"] == 2 and sw["n_min_fde_3s"] == 3


def test_no_valid_step_gives_nan_ade() -> None:
    gt, valid, hd = straight_gt(b=2)
    valid[1] = False
    pred = replicate(gt, 2)
    with np.errstate(all="raise"):
        d = displacement_metrics(pred, gt, valid)
        w = womd_metrics(pred, gt, valid, hd, np.full(2, HIGH_SPEED))
    assert d["min_ade"][0] == 0.0 and math.isnan(d["min_ade"][1])
    for v in w.values():
        assert v[0] == 0.0 and math.isnan(v[1])
    s = summarise(d)
    assert s["n_min_ade"] == 1 and s["min_ade"] == 0.0


def test_summarise_all_nan_metric() -> None:
    s = summarise({"m": np.array([np.nan, np.nan]), "x": np.array([1.0, 3.0])})
    assert math.isnan(s["m"]) and s["n_m"] == 0
    assert s["x"] == 2.0 and s["n_x"] == 2 and s["n"] == 2
    assert isinstance(s["x"], float) and isinstance(s["n_x"], int)


# ----------------------------------------------------------------- WOMD miss rule


def test_speed_scale() -> None:
    np.testing.assert_allclose(
        speed_scale(np.array([0.0, 1.0, 1.4, 6.2, 11.0, 30.0])), [0.5, 0.5, 0.5, 0.75, 1.0, 1.0]
    )
    assert float(speed_scale(HIGH_SPEED)) == 1.0


def test_longitudinal_miss_at_3s_high_speed() -> None:
    assert womd_at_3s(1.9, 0.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(2.1, 0.0, HIGH_SPEED) == 1.0
    assert womd_at_3s(-2.1, 0.0, HIGH_SPEED) == 1.0


def test_lateral_miss_at_3s() -> None:
    assert womd_at_3s(0.0, 0.9, HIGH_SPEED) == 0.0
    assert womd_at_3s(0.0, 1.1, HIGH_SPEED) == 1.0
    assert womd_at_3s(0.0, -1.1, HIGH_SPEED) == 1.0


def test_low_speed_halves_thresholds() -> None:
    assert womd_at_3s(1.5, 0.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(1.5, 0.0, LOW_SPEED) == 1.0  # lon threshold 1.0
    assert womd_at_3s(0.9, 0.0, LOW_SPEED) == 0.0
    assert womd_at_3s(0.0, 0.7, HIGH_SPEED) == 0.0
    assert womd_at_3s(0.0, 0.7, LOW_SPEED) == 1.0  # lat threshold 0.5
    assert womd_at_3s(0.0, 0.4, LOW_SPEED) == 0.0


def test_heading_rotated_90_swaps_lateral_and_longitudinal() -> None:
    # Offset along +x: longitudinal under heading 0, lateral under heading 90 degrees.
    assert womd_at_3s(1.5, 0.0, HIGH_SPEED, heading=0.0) == 0.0
    assert womd_at_3s(1.5, 0.0, HIGH_SPEED, heading=math.pi / 2) == 1.0
    # Offset along +y: lateral under heading 0, longitudinal under heading 90 degrees.
    assert womd_at_3s(0.0, 1.5, HIGH_SPEED, heading=0.0) == 1.0
    assert womd_at_3s(0.0, 1.5, HIGH_SPEED, heading=math.pi / 2) == 0.0
    # Under heading 90 degrees a +y error is longitudinal: threshold 2.0, not 1.0.
    assert womd_at_3s(0.0, 1.9, HIGH_SPEED, heading=math.pi / 2) == 0.0
    assert womd_at_3s(0.0, 2.1, HIGH_SPEED, heading=math.pi / 2) == 1.0
    assert womd_at_3s(0.0, -2.1, HIGH_SPEED, heading=-math.pi / 2) == 1.0
    # Unwrapped headings behave like their wrapped equivalents.
    assert womd_at_3s(1.5, 0.0, HIGH_SPEED, heading=math.pi / 2 + 4 * math.pi) == 1.0


def test_heading_aligned_errors_components() -> None:
    pred_at = np.array([[[1.0, 1.0], [0.0, 1.0], [3.0, 0.0]]])  # (1, 3, 2)
    lat, lon = heading_aligned_errors(pred_at, np.zeros((1, 2)), np.array([math.pi / 4]))
    np.testing.assert_allclose(lon[0], [math.sqrt(2), math.sqrt(0.5), 3 * math.sqrt(0.5)])
    np.testing.assert_allclose(lat[0], [0.0, math.sqrt(0.5), -3 * math.sqrt(0.5)], atol=1e-12)
    lat, lon = heading_aligned_errors(pred_at, np.zeros((1, 2)), np.zeros(1))
    np.testing.assert_array_equal(lon[0], [1.0, 0.0, 3.0])
    np.testing.assert_array_equal(lat[0], [1.0, 1.0, 0.0])  # positive = left of the heading


def test_exactly_at_threshold_is_not_a_miss() -> None:
    assert womd_at_3s(2.0, 0.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(-2.0, 0.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(0.0, 1.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(0.0, -1.0, HIGH_SPEED) == 0.0
    assert womd_at_3s(2.0, 1.0, HIGH_SPEED) == 0.0


def test_sample_is_a_miss_only_if_all_k_miss() -> None:
    gt, valid, hd = straight_gt(b=2)
    pred = replicate(gt, 6)
    pred[..., 1] += 5.0  # every prediction misses laterally
    pred[1, 3] = gt[1]  # sample 1 has one good prediction
    w = womd_metrics(pred, gt, valid, hd, np.full(2, HIGH_SPEED))
    for t in ("3s", "5s", "8s"):
        np.testing.assert_array_equal(w[f"miss_{t}"], [1.0, 0.0])
    assert summarise(w)["miss_8s"] == 0.5


def test_thresholds_grow_with_horizon() -> None:
    # Lateral 1.5 m: a miss at 3 s (1.0), not at 5 s (1.8) or 8 s (3.0).
    gt, valid, hd = straight_gt()
    pred = replicate(gt, 1)
    pred[..., 1] += 1.5
    w = womd_metrics(pred, gt, valid, hd, np.array([HIGH_SPEED]))
    assert (w["miss_3s"][0], w["miss_5s"][0], w["miss_8s"][0]) == (1.0, 0.0, 0.0)
    pred[..., 1] += 1.0  # 2.5 m: misses at 3 s and 5 s, not at 8 s
    w = womd_metrics(pred, gt, valid, hd, np.array([HIGH_SPEED]))
    assert (w["miss_3s"][0], w["miss_5s"][0], w["miss_8s"][0]) == (1.0, 1.0, 0.0)


def test_min_ade_3s_uses_only_2hz_points_up_to_index_29() -> None:
    gt, valid, hd = straight_gt()
    pred = replicate(gt, 1)
    pred[0, 0, 4, 1] += 6.0  # 2 Hz point, counted at every horizon
    pred[0, 0, [0, 5, 13, 28], 1] += 100.0  # 10 Hz-only steps: never counted
    pred[0, 0, 34, 1] += 10.0  # first 2 Hz point after index 29
    w = womd_metrics(pred, gt, valid, hd, np.array([HIGH_SPEED]))
    assert w["min_ade_3s"][0] == pytest.approx(6.0 / 6)  # points 4, 9, ..., 29
    assert w["min_ade_5s"][0] == pytest.approx(16.0 / 10)  # points 4, ..., 49
    assert w["min_ade_8s"][0] == pytest.approx(16.0 / 16)
    assert w["min_fde_3s"][0] == 0.0
    # The full-rate ADE does see the 10 Hz-only steps.
    assert displacement_metrics(pred, gt, valid)["min_ade"][0] == pytest.approx(416.0 / 80)


def test_womd_min_ade_skips_invalid_2hz_points() -> None:
    gt, valid, hd = straight_gt()
    pred = replicate(gt, 1)
    pred[0, 0, WOMD_2HZ_INDICES, 1] = gt[0, WOMD_2HZ_INDICES, 1] + np.arange(16)
    valid[0, 9] = False  # drop the point with error 1
    w = womd_metrics(pred, gt, valid, hd, np.array([HIGH_SPEED]))
    assert w["min_ade_3s"][0] == pytest.approx((0 + 2 + 3 + 4 + 5) / 5)
    assert w["min_fde_3s"][0] == pytest.approx(5.0)


def test_shape_errors() -> None:
    gt, valid, hd = straight_gt()
    with pytest.raises(ValueError):
        displacement_metrics(gt, gt, valid)
    with pytest.raises(ValueError):
        womd_metrics(replicate(gt, 1)[:, :, :40], gt[:, :40], valid[:, :40], hd[:, :40], np.ones(1))


# ----------------------------------------------------------------- constant velocity


def test_constant_velocity_straight_line() -> None:
    pos = np.array([[0.0, 0.0], [1.0, -2.0]])
    vel = np.array([[10.0, 0.0], [3.0, 4.0]])
    out = constant_velocity(pos, vel)
    assert out.shape == (2, 80, 2)
    t = (np.arange(80) + 1) * 0.1
    np.testing.assert_allclose(out[0, :, 0], 10.0 * t)
    np.testing.assert_array_equal(out[0, :, 1], 0.0)
    np.testing.assert_allclose(out[0, 0], [1.0, 0.0])  # 0.1 s after the current step
    np.testing.assert_allclose(out[0, -1], [80.0, 0.0])  # 8 s
    np.testing.assert_allclose(out[1, -1], [1.0 + 24.0, -2.0 + 32.0])
    step = np.diff(out[1], axis=0)
    np.testing.assert_allclose(np.linalg.norm(step, axis=-1), 0.5)  # 5 m/s * 0.1 s
    assert constant_velocity(pos, vel, steps=5, dt=0.5).shape == (2, 5, 2)


def test_constant_velocity_from_history_uses_current_step() -> None:
    hist = np.zeros((1, 11, 6))
    hist[0, :, 0] = np.arange(-10, 1) * 1.2  # x, ending at the origin
    hist[0, :, 2] = 1.0  # cos heading
    hist[0, :, 4] = 12.0  # vx at every step...
    hist[0, :9, 4] = 99.0  # ...but only the current one (index 10) matters
    out = constant_velocity_from_history(hist)
    t = (np.arange(80) + 1) * 0.1
    np.testing.assert_allclose(out[0, :, 0], 12.0 * t)
    np.testing.assert_array_equal(out[0, :, 1], 0.0)
    # A perfect CV prediction of a constant-speed truth scores zero.
    gt, valid, hd = straight_gt(speed=12.0)
    w = womd_metrics(out[:, None], gt, valid, hd, np.array([12.0]))
    assert all(float(v[0]) == pytest.approx(0.0, abs=1e-12) for v in w.values())


def test_spread_averages_over_the_valid_ground_truth_steps_only():
    """Two samples that agree until step 40 and part by 4 m after it: over all 80 steps the
    spread is 1 m; with the truth valid on the first 40 steps only it is 0 (the ADEs'
    steps); a sample with no valid step is NaN."""
    gt, valid, _ = straight_gt(2)
    pred = replicate(gt, 2)
    pred[:, 1, 40:, 1] += 4.0
    np.testing.assert_allclose(spread_metrics(pred, gt, valid)["spread"], [1.0, 1.0])
    valid[0, 40:] = False
    valid[1, 30:] = False
    valid[1, 60:] = True             # valid 0..29 and 60..79: 20 of 50 steps 2 m off the mean
    np.testing.assert_allclose(spread_metrics(pred, gt, valid)["spread"], [0.0, 0.8])
    valid[1] = False
    spread = spread_metrics(pred, gt, valid)["spread"]
    assert spread[0] == 0.0 and math.isnan(spread[1])
