"""Synthetic sample-store arrays and stores with the features stage's layout, for the model
benchmarks (see bench_models.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from features.config import FUTURE_STEPS
from features.schema import EVAL_ALL_M, EVAL_LANES, EVAL_ROAD_EDGES, MAP_CHANNELS, sample_arrays
from latent.synthetic import smooth_trajectories, truncated_valid
from models.inputs import SCENE_ARRAYS


BATCH = 256
# The features stage's store layout (pipelines/stages/features.py).
CHUNK_BYTES = 4 * 2**20
SAMPLES_PER_CHUNK = 64
STORE_CODEC = BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")
TRAIN_READS = SCENE_ARRAYS + ("future", "future_valid")
"""The arrays the training path reads from the sample store (z_norm comes from the latents)."""


# -- synthetic samples and the store ------------------------------------------------------------

def _counts(rng: np.random.Generator, n: int, lo: int, hi: int) -> np.ndarray:
    """Valid entities per sample in [lo, hi]; every 8th sample has hi (a batch's densest
    sample fixes the encoder's token count, as in real data)."""
    c = rng.integers(lo, hi + 1, n)
    c[::8] = hi
    return c


def _nearest_first(xy: np.ndarray) -> np.ndarray:
    """(n, E, 2) positions sorted by distance to the ego along E."""
    order = np.argsort(np.hypot(xy[..., 0], xy[..., 1]), axis=1)
    return np.take_along_axis(xy, order[..., None], 1)


def synthetic_arrays(n: int, seed: int = 0, num_agents: int = 16, num_polylines: int = 64,
                     points: int = 10) -> dict[str, np.ndarray]:
    """Store arrays (features.schema names and dtypes) of n plausible samples: nearest-first
    lane polylines 75-100 % valid (2.2 m spacing, gentle curvature, per-polyline channels
    repeated on the points, 15 % with a signal), agents about half valid, a moving ego, smooth
    futures with route / endpoint goals taken from them; padding is zeros."""
    rng = np.random.default_rng(seed)
    ch = {c: i for i, c in enumerate(MAP_CHANNELS)}
    # Map.
    p, k = num_polylines, points
    start = np.stack([rng.uniform(-60, 80, (n, p)), rng.uniform(-40, 40, (n, p))], -1)
    start = _nearest_first(start)
    heading = rng.uniform(-np.pi, np.pi, (n, p, 1)) + rng.normal(0, 0.02, (n, p, 1)) * np.arange(k)
    seg = 2.2 * np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = start[:, :, None] + np.concatenate([np.zeros_like(seg[:, :, :1]),
                                             np.cumsum(seg[:, :, :-1], 2)], 2)
    m = np.zeros((n, p, k, len(MAP_CHANNELS)), np.float32)
    m[..., ch["x"]], m[..., ch["y"]] = xy[..., 0], xy[..., 1]
    m[..., ch["dir_cos"]], m[..., ch["dir_sin"]] = np.cos(heading), np.sin(heading)
    m[..., ch["is_lane"]] = 1
    m[..., ch["type_code"]] = rng.choice([1, 2, 3], (n, p, 1), p=[0.2, 0.7, 0.1])
    signal = rng.random((n, p)) < 0.15
    state = rng.integers(1, 9, (n, p))
    m[..., ch["has_signal"]] = signal[..., None]
    m[..., ch["signal_stop"]] = (signal & np.isin(state, (1, 4, 7)))[..., None]
    m[..., ch["signal_caution"]] = (signal & np.isin(state, (2, 5, 8)))[..., None]
    m[..., ch["signal_go"]] = (signal & np.isin(state, (3, 6)))[..., None]
    m[..., ch["signal_state"]] = (state * signal)[..., None]
    map_valid = np.arange(p) < _counts(rng, n, int(0.75 * p), p)[:, None]
    m *= map_valid[..., None, None]
    # Agents.
    a = num_agents
    ag = np.zeros((n, a, 11), np.float32)
    pos = np.stack([rng.uniform(-15, 80, (n, a)), rng.uniform(-30, 30, (n, a))], -1)
    pos = _nearest_first(pos)
    yaw = rng.normal(0, 0.3, (n, a)) + np.pi * (rng.random((n, a)) < 0.3)
    speed = rng.uniform(0, 15, (n, a)) * (rng.random((n, a)) < 0.7)
    kind = rng.choice(3, (n, a), p=[0.8, 0.15, 0.05])
    ag[..., 0:2] = pos
    ag[..., 2], ag[..., 3] = speed * np.cos(yaw), speed * np.sin(yaw)
    ag[..., 4], ag[..., 5] = np.cos(yaw), np.sin(yaw)
    ag[..., 6] = np.where(kind == 1, 0.8, rng.normal(4.6, 0.4, (n, a)))
    ag[..., 7] = np.where(kind == 1, 0.8, rng.normal(1.9, 0.15, (n, a)))
    ag[..., 8], ag[..., 9] = kind == 0, kind == 1
    ag[..., 10] = (kind == 0) & (speed == 0) & (rng.random((n, a)) < 0.5)
    agents_valid = np.arange(a) < _counts(rng, n, 3, 13)[:, None]
    ag *= agents_valid[..., None]
    # Ego history (moving along +x, current step last), future and goals.
    v = rng.uniform(0, 20, n)
    steps = np.arange(-10, 1) * 0.1
    ego = np.zeros((n, 11, 6), np.float32)
    ego[..., 0] = v[:, None] * steps
    ego[..., 1] = rng.normal(0, 0.02, (n, 11))
    ego[..., 2] = 1
    ego[..., 4] = v[:, None]
    ego_valid = np.ones((n, 11), bool)
    ego_valid[rng.random(n) < 0.05, :3] = False
    ego *= ego_valid[..., None]
    future = smooth_trajectories(n, rng, noise_m=0.02).astype(np.float32)
    future_valid = truncated_valid(n, rng, share=0.1)
    d = np.diff(future, axis=1, prepend=np.zeros_like(future[:, :1]))
    future_heading = np.arctan2(d[..., 1], d[..., 0]).astype(np.float32)
    future *= future_valid[..., None]
    future_heading *= future_valid
    route = np.array([9, 19, 29, 39, 49])
    return {
        "ego_history": ego, "ego_history_valid": ego_valid, "agents": ag,
        "agents_valid": agents_valid, "map": m, "map_valid": map_valid,
        "goal_route": future[:, route].copy(), "goal_route_valid": future_valid[:, route].copy(),
        "goal_endpoint": future[:, -1].copy(), "goal_endpoint_valid": future_valid[:, -1].copy(),
        "future": future, "future_heading": future_heading, "future_valid": future_valid,
        **eval_arrays(ag, agents_valid, xy, heading, map_valid, (future, future_valid)),
    }


def _path_pieces(future: np.ndarray, valid: np.ndarray, k: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, M, k, 2) pieces of k points along the origin + future (consecutive pieces share a
    point), their (n, M, k) headings and (n, M) validity (every point valid)."""
    n = len(future)
    xy = np.concatenate([np.zeros((n, 1, 2), future.dtype), future], 1)
    ok = np.concatenate([np.ones((n, 1), bool), valid], 1)
    starts = np.arange(0, xy.shape[1] - k + 1, k - 1)
    idx = starts[:, None] + np.arange(k)
    pieces, piece_ok = xy[:, idx], ok[:, idx].all(-1)
    d = np.diff(pieces, axis=2)
    d = np.concatenate([d, d[:, :, -1:]], 2)
    return pieces, np.arctan2(d[..., 1], d[..., 0]), piece_ok


def eval_arrays(agents: np.ndarray, agents_valid: np.ndarray, lane_xy: np.ndarray,
                lane_heading: np.ndarray, lanes_valid: np.ndarray,
                path: tuple[np.ndarray, np.ndarray], edge_offset_m: float = 4.0
                ) -> dict[str, np.ndarray]:
    """The evaluation-only ``eval_*`` arrays (features.schema) of synthetic samples, so that
    scoring runs the safety metrics as on a schema-2 store: agents (n, A, 11) move at their
    current velocity for the 80 future steps; the drivable centrelines are pieces of K points
    along `path` (the ego's (n, 80, 2) future and (n, 80) valid mask), then the random
    lanes (n, P, K, 2) with headings (n, P, K), and each has a road edge
    `edge_offset_m` to its left and to its right (interleaved, so the valid pieces stay a
    prefix; the road on their left, at the ego's ground, their neighbouring points one step
    beyond their ends); every piece is stored (eval_map_radius = EVAL_ALL_M). For timing: the
    lanes and edges cross the path where the random lanes do, so the rates they give mean
    nothing."""
    n, k = len(agents_valid), lane_xy.shape[2]
    px, ph, pv = _path_pieces(*path, k)     # first: logged driving is on a lane
    lane_xy = np.concatenate([px, lane_xy], 1)[:, :EVAL_LANES]
    lane_heading = np.concatenate([ph, lane_heading], 1)[:, :EVAL_LANES]
    lanes_valid = np.concatenate([pv, lanes_valid], 1)[:, :EVAL_LANES]
    order = np.argsort(~lanes_valid, axis=1, kind="stable")   # the valid pieces a prefix
    lane_xy = np.take_along_axis(lane_xy, order[..., None, None], 1)
    lane_heading = np.take_along_axis(lane_heading, order[..., None], 1)
    lanes_valid = np.take_along_axis(lanes_valid, order, 1)
    p = lane_xy.shape[1]
    t = 0.1 * np.arange(1, FUTURE_STEPS + 1)
    fut = agents[:, :, None, 0:2] + agents[:, :, None, 2:4] * t[:, None]
    fut_valid = np.repeat(agents_valid[:, :, None], FUTURE_STEPS, axis=2)
    fut_heading = np.repeat(np.arctan2(agents[..., 5], agents[..., 4])[..., None],
                            FUTURE_STEPS, axis=2)
    lanes = np.zeros((n, EVAL_LANES, k, 2), np.float32)
    lanes[:, :p] = lane_xy
    lanes_v = np.zeros((n, EVAL_LANES), bool)
    lanes_v[:, :p] = lanes_valid
    normal = np.stack([-np.sin(lane_heading), np.cos(lane_heading)], -1)
    # WOMD draws road edges with the road on their left: the left one runs against the lane
    left = (lane_xy + edge_offset_m * normal)[:, :, ::-1]
    sides = np.stack([left, lane_xy - edge_offset_m * normal], 2)
    e = min(2 * p, EVAL_ROAD_EDGES)
    edges = np.zeros((n, EVAL_ROAD_EDGES, k, 2), np.float32)
    edges[:, :e] = sides.reshape(n, 2 * p, k, 2)[:, :e]
    edges_v = np.zeros((n, EVAL_ROAD_EDGES), bool)
    edges_v[:, :e] = np.repeat(lanes_valid, 2, axis=1)[:, :e]
    # the points one step beyond each end, on the edge's line; every point at the ego's ground
    ends = np.zeros((n, EVAL_ROAD_EDGES, 2, 3), np.float32)
    ends[..., 0, :2] = 2 * edges[:, :, 0] - edges[:, :, 1]
    ends[..., 1, :2] = 2 * edges[:, :, -1] - edges[:, :, -2]
    return {
        "eval_agents_future": (fut * fut_valid[..., None]).astype(np.float32),
        "eval_agents_future_heading": (fut_heading * fut_valid).astype(np.float32),
        "eval_agents_future_valid": fut_valid,
        "eval_ego_size": np.tile(np.float32([4.8, 2.0]), (n, 1)),
        "eval_lanes": lanes * lanes_v[..., None, None], "eval_lanes_valid": lanes_v,
        "eval_road_edges": edges * edges_v[..., None, None], "eval_road_edges_valid": edges_v,
        "eval_road_edges_z": np.zeros((n, EVAL_ROAD_EDGES, k), np.float32),
        "eval_road_edges_ends": ends * edges_v[..., None, None],
        "eval_road_edges_ends_valid": np.repeat(edges_v[..., None], 2, axis=2),
        "eval_map_radius": np.full((n, 2), EVAL_ALL_M, np.float32),
    }


def chunk_rows(per_sample_shape: tuple[int, ...], dtype: np.dtype) -> int:
    """The features stage's rule: a multiple of 64 samples, at most 4 MiB uncompressed."""
    per_sample = int(np.prod(per_sample_shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    return SAMPLES_PER_CHUNK * max(1, CHUNK_BYTES // max(1, per_sample * SAMPLES_PER_CHUNK))


def write_store(path: Path, arrays: dict[str, np.ndarray]) -> zarr.Group:
    """A one-split sample store in the features stage's layout; returns the split group."""
    n = len(arrays["future"])
    group = zarr.open_group(str(path), mode="w")
    for spec in sample_arrays():
        if spec.name not in arrays:
            raise KeyError(f"{spec.name}: features.schema has it, synthetic_arrays does not "
                           f"(benchmarks/_model_inputs.py)")
        a = arrays[spec.name]
        assert a.shape[1:] == spec.shape and a.dtype == spec.dtype, spec
        z = group.create_array(spec.name, shape=a.shape, dtype=a.dtype,
                               chunks=(min(n, chunk_rows(spec.shape, spec.dtype)), *spec.shape),
                               compressors=STORE_CODEC, fill_value=0)
        z[...] = a
    return group


def store_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


# -- timing helpers ------------------------------------------------------------------------------
