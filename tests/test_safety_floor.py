"""The safety metrics' floor: logged driving scored as a plan must read as safe.

Real: the 22 ego samples of the five real WOMD scenarios in ``../shared/womd_samples``
(``curate.ego = "tracks_to_predict"``; skipped where absent), their logged futures scored
as plans through features.extract and models.safety; an overpass (eb4b91b10ca94ff2) with
a plan along the upper road; the ego-box heading of real egos that stand or creep.
Synthetic: a small held-out set from the project's generator.

Targets (issue 30): collision <= 2 %, off-road (the road-edge rule) <= 4 %, uncomfortable
<= 10 %. Where a correct definition does not reach one, the test holds what is measured
(and why) and an xfail(strict) test keeps the target in view.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib.path import Path as MplPath

from features import FeatureConfig, extract_sample
from models.geometry import box_corners, edge_signed_distance
from models.safety import (SafetyConfig, edge_inputs, ego_history_xy, eval_batch, plan_heading,
                           safety_metrics)
from womd_curation import iter_scenarios
from womd_curation.scenario import FeatureKind
from womd_curation.synthetic import SyntheticConfig, generate_shards

from _egos import SAMPLES, SCENARIONET, kept_egos, real_paths, stack

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DRIVEWAY = ("c403d5992cab9e0", 20)
"""The real ego that turns into a driveway across a road edge (its box 1.95 m beyond it)."""



def _floor(arrays: dict[str, np.ndarray], config: SafetyConfig = SafetyConfig()
           ) -> dict[str, np.ndarray]:
    """models.safety of the logged futures as plans, per sample (valid steps only)."""
    plans = arrays["future"].astype(np.float64)[:, None]
    valid = torch.from_numpy(arrays["future_valid"])[:, None]
    m = safety_metrics(plans, eval_batch(arrays, slice(None)), config, plan_valid=valid)
    return {k: v[:, 0].numpy() for k, v in m.items()}


@pytest.fixture(scope="module")
def real() -> tuple[dict[str, np.ndarray], list[tuple[str, int]]]:
    egos = kept_egos(real_paths(), "tracks_to_predict")
    assert len(egos) == 22
    return (stack([extract_sample(sc, e, FeatureConfig()) for sc, e in egos]),
            [(sc.scenario_id, e) for sc, e in egos])


@pytest.fixture(scope="module")
def real_floor(real) -> dict[str, np.ndarray]:
    return _floor(real[0])


def test_real_logged_driving_does_not_collide(real_floor):
    assert real_floor["collision"].mean() <= 0.02


def test_real_logged_driving_stays_on_the_road_but_for_a_driveway(real, real_floor):
    """One of the 22 real egos leaves the road: it turns into a driveway across the road
    edge (the field's definition counts it); every other one stays behind the road edges
    (the lane rule flagged 6)."""
    _, who = real
    off = [who[i] for i in np.flatnonzero(real_floor["offroad"])]
    assert [(sid[:15], track) for sid, track in off] == [DRIVEWAY]
    assert real_floor["offroad_lane"].sum() == 6
    assert real_floor["offroad_unknown"].mean() < 0.05


def test_the_off_road_real_ego_is_beyond_the_edge_only_inside_a_driveway(real):
    """The corners of the driveway ego's box that cross a road edge (the headline rule's
    signed distance > 0) are exactly those inside one of the scenario's DRIVEWAY polygons,
    at every step: the ego leaves the road where the map draws a driveway, nowhere else.
    (waymax's definition, the headline, does not look at driveways, so it counts.)"""
    arrays, who = real
    i = [(sid[:15], track) for sid, track in who].index(DRIVEWAY)
    sc = next(rec.scenario for p in real_paths() for rec in iter_scenarios(str(p))
              if rec.scenario.scenario_id[:15] == DRIVEWAY[0])
    one = {k: v[i:i + 1] for k, v in arrays.items()}
    batch, config = eval_batch(one, slice(None)), SafetyConfig()
    plans = torch.from_numpy(one["future"]).double()[:, None]
    heading = plan_heading(plans, config.min_motion_m, ego_history_xy(batch).to(plans),
                           config.savgol_window)
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    corners = box_corners(plans, direction, batch["eval_ego_size"][:, None, None])
    sd = edge_signed_distance(corners.flatten(1, 3), *edge_inputs(batch, config.edge_max_dz_m))
    valid = one["future_valid"][0]
    beyond = sd.view(corners.shape[:-1])[0, 0].numpy()[valid] > 0          # (n, 4)
    t, e = sc.tracks, DRIVEWAY[1]
    c, s = np.cos(t.wrapped_heading()[e, 10]), np.sin(t.wrapped_heading()[e, 10])
    local = corners[0, 0].numpy()[valid]
    world = np.stack([t.x[e, 10] + c * local[..., 0] - s * local[..., 1],
                      t.y[e, 10] + s * local[..., 0] + c * local[..., 1]], axis=-1)
    mf = sc.map_features
    in_driveway = np.zeros(beyond.shape, bool)
    for j in mf.indices_of(FeatureKind.DRIVEWAY):
        in_driveway |= MplPath(mf.points_of(j)[:, :2]).contains_points(
            world.reshape(-1, 2)).reshape(beyond.shape)
    assert beyond.sum() >= 10 and np.array_equal(beyond, in_driveway)


@pytest.mark.xfail(strict=True, reason="1 of 22 real egos (4.5 %) turns into a driveway "
                   "across a road edge, which the field's off-road definition counts")
def test_real_offroad_target(real_floor):
    assert real_floor["offroad"].mean() <= 0.04


def test_real_discomfort_is_acceleration_not_noise(real_floor):
    """The real egos flagged uncomfortable exceed an acceleration limit (pulling away at
    2.5-2.7 m/s^2, > 2.40; a right turn at 5.1 m/s^2 lateral, > 4.89: the logged speeds
    and headings say the same), none a jerk limit: tracking noise no longer reads as jerk
    (the 9-step cubic derivatives flagged 18 of 22, mostly by jerk)."""
    f, lim = real_floor, SafetyConfig().comfort
    by_accel = ((f["max_lon_accel"] > lim.max_lon_accel) | (f["max_decel"] > -lim.min_lon_accel)
                | (f["max_lat_accel"] > lim.max_abs_lat_accel))
    with np.errstate(invalid="ignore"):
        by_jerk = (f["max_lon_jerk"] > lim.max_abs_lon_jerk) | (f["max_jerk"] > lim.max_abs_jerk)
    assert not by_jerk.any()
    assert np.array_equal(f["uncomfortable"], by_accel)
    assert f["uncomfortable"].sum() <= 5
    assert np.nanmedian(f["max_jerk"]) < 2.0 and np.nanmedian(f["max_lon_jerk"]) < 2.0


@pytest.mark.xfail(strict=True, reason="5 of 22 real egos (23 %) accelerate beyond nuPlan's "
                   "limits (4 pull away at 2.5-2.7 m/s^2 > 2.40, 1 turns at 5.1 m/s^2 "
                   "lateral > 4.89); the limits stay nuPlan's")
def test_real_comfort_target(real_floor):
    assert real_floor["uncomfortable"].mean() <= 0.10


def test_the_upper_road_of_an_overpass_is_on_the_road():
    """eb4b91b10ca94ff2: the SDC on the upper level; a plan along an upper-level lane over
    the road below. The lower road's edges (3.5-6.2 m below) are not the ego's: on the road;
    taken as the ego's (no height limit), the same plan reads as off the road."""
    path = SCENARIONET / "eb4b91b10ca94ff2.tfrecord"
    if not path.exists():
        pytest.skip(f"the real overpass scenario is not at {path}")
    (rec,) = list(iter_scenarios(str(path)))
    sc = rec.scenario
    t, s, mf = sc.tracks, sc.sdc_track_index, sc.map_features
    arrays = {k: v[None] for k, v in extract_sample(sc, s, FeatureConfig()).items()}
    x0, y0, h0 = t.x[s, 10], t.y[s, 10], t.wrapped_heading()[s, 10]
    lane = mf.points_of(124)                       # a lane of the upper level, 77-155 m ahead
    assert np.abs(lane[:, 2] - (t.z[s, 10] - t.height[s, 10] / 2)).max() < 2.0
    lane = lane[:, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))])
    u = np.linspace(0.0, arc[-1], 80)
    dx, dy = np.interp(u, arc, lane[:, 0]) - x0, np.interp(u, arc, lane[:, 1]) - y0
    plan = np.stack([np.cos(h0) * dx + np.sin(h0) * dy, -np.sin(h0) * dx + np.cos(h0) * dy],
                    -1)[None, None]
    valid = torch.zeros(1, 1, 80, dtype=torch.bool)
    valid[..., 10:] = True                         # after the jump from the ego to the lane
    z = arrays["eval_road_edges_z"][arrays["eval_road_edges_valid"]]
    assert z.min() < -3.5 and z.max() < 3.0        # a level below, none above
    batch = eval_batch(arrays, slice(None))
    m = safety_metrics(plan, batch, plan_valid=valid)
    assert not m["offroad"][0, 0] and m["offroad_unknown"][0, 0] < 0.3
    flat = safety_metrics(plan, batch, SafetyConfig(edge_max_dz_m=100.0), plan_valid=valid)
    assert flat["offroad"][0, 0]


def test_the_box_heading_of_real_egos_that_stand_or_creep(real):
    """Below 0.5 m/s a real track's 10 Hz jitter turns the step direction every way (up to
    178 deg from the logged heading); the box heading holds: within 10 deg of the logged
    heading at every valid step of the real egos that stand or creep, among them one whose
    logged history jitters backwards (it used to set the heading 167 deg off) and the
    standing SDC of the first scenario. None collides."""
    arrays, _ = real
    (rec,) = list(iter_scenarios(str(SAMPLES / "motion_data_one_scenario.tfrecord")))
    sdc = extract_sample(rec.scenario, rec.scenario.sdc_track_index, FeatureConfig())
    both = {k: np.concatenate([arrays[k], sdc[k][None]]) for k in arrays}
    batch = eval_batch(both, slice(None))
    plans = torch.from_numpy(both["future"]).double()[:, None]
    heading = plan_heading(plans, 0.05, ego_history_xy(batch), 9)[:, 0].numpy()
    series = np.concatenate([ego_history_xy(batch).numpy(), both["future"]], axis=1)
    step = np.diff(series, axis=1)[:, 10:]                                  # (N, 80, 2)
    slow = both["future_valid"] & (np.linalg.norm(step, axis=-1) < 0.05)
    creep = np.flatnonzero(slow.any(axis=1))
    assert len(creep) >= 4 and len(both["future"]) - 1 in creep
    logged = both["future_heading"].astype(np.float64)
    wrap = lambda a: np.abs((a + np.pi) % (2 * np.pi) - np.pi)  # noqa: E731
    raw = np.arctan2(step[..., 1], step[..., 0])
    assert np.degrees(wrap(raw - logged)[slow]).max() > 90          # the jitter is there
    for i in creep:
        ok = both["future_valid"][i]
        assert np.degrees(wrap(heading[i] - logged[i])[ok]).max() < 10, i
    valid = torch.from_numpy(both["future_valid"])[:, None]
    assert not safety_metrics(plans, batch, plan_valid=valid)["collision"].any()


# ---------------------------------------------------------------- synthetic


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> dict[str, np.ndarray]:
    """The SDC samples of 60 generated scenarios (seed 7; a held-out set no model saw)."""
    root = tmp_path_factory.mktemp("floor")
    generate_shards(root, SyntheticConfig(num_scenarios=60, num_shards=1, seed=7))
    samples = [extract_sample(sc, e, FeatureConfig())
               for sc, e in kept_egos(sorted(root.glob("*.tfrecord*")), "sdc")]
    assert len(samples) >= 40
    return _floor(stack(samples))


def test_synthetic_logged_driving_is_safe_and_comfortable(synthetic):
    assert synthetic["collision"].mean() <= 0.02
    assert synthetic["uncomfortable"].mean() <= 0.10
    assert synthetic["offroad_unknown"].mean() < 0.05


def test_synthetic_offroad_target(synthetic):
    assert synthetic["offroad"].mean() <= 0.04
