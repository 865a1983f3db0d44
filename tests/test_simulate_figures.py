"""The simulate stage's figures (pipelines.simulation.figures) on hand-made metrics and
rollouts tables and a tiny sample store: which runs and scenes are drawn, the files."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import zarr
from PIL import Image, ImageSequence

from pipelines.simulation.figures import (SCENE_ARRAYS, choose_scenes, main_runs,
                                          read_scenes, rollout_tracks, rollouts_figure,
                                          run_labels, write_figures)

N, A, T = 4, 3, 80
CONFIG = {"agents": ["log", "idm"], "replan_every": 10, "figure_scenes": 2, "animation": True}
RUNS = {"log_replay|-|log|R10": ("log_replay", "-", "log", 10),
        "constant_velocity|-|log|R10": ("constant_velocity", "-", "log", 10),
        "bc_mlp|-|idm|R10": ("bc_mlp", "-", "idm", 10),      # reactive: not drawn
        "bc_mlp|-|log|R5": ("bc_mlp", "-", "log", 5)}         # the replan sweep: not drawn
STATUS = {  # (sample, run) -> status; everything else "ok"
    (2, "log_replay|-|log|R10"): "the logged ego is invalid at 3 of the 80 simulated steps",
    **{(3, r): "no road edge in the map" for r in RUNS}}
ADE = {0: (0.1, 0.5), 1: (0.1, 9.0), 2: (0.1, 2.0), 3: (0.0, 0.0)}  # log replay, const. vel.


@pytest.fixture(scope="module")
def group(tmp_path_factory) -> str:
    """A straight two-lane road along x (edges at y = +-6 m), an agent ahead at 5 m/s."""
    path = tmp_path_factory.mktemp("store") / "heldout"
    t = np.arange(1, T + 1) * 0.1
    lanes = np.zeros((N, 8, 10, 2), np.float32)
    lanes[:, 0, :, 0] = np.linspace(-20, 120, 10)
    edges = np.zeros((N, 4, 10, 2), np.float32)
    edges[:, :2, :, 0] = np.linspace(-20, 120, 10)
    edges[:, 0, :, 1], edges[:, 1, :, 1] = -6.0, 6.0
    agents = np.zeros((N, A, 11), np.float32)
    agents[:, 0, :8] = (20, 0, 5, 0, 1, 0, 4.5, 1.9)
    fut_agents = np.zeros((N, A, T, 2), np.float32)
    fut_agents[:, 0, :, 0] = 20 + 5 * t
    arrays = {"eval_lanes": lanes, "eval_lanes_valid": np.arange(8)[None].repeat(N, 0) < 1,
              "eval_road_edges": edges,
              "eval_road_edges_valid": np.arange(4)[None].repeat(N, 0) < 2,
              "eval_agents_future": fut_agents,
              "eval_agents_future_heading": np.zeros((N, A, T), np.float32),
              "eval_agents_future_valid": np.arange(A)[None, :, None].repeat(N, 0)
              .repeat(T, 2) < 1,
              "agents": agents, "agents_valid": np.arange(A)[None].repeat(N, 0) < 1,
              "eval_ego_size": np.tile(np.float32([4.8, 2.0]), (N, 1)),
              "future": np.stack([10 * t, 0 * t], -1)[None].repeat(N, 0).astype(np.float32),
              "future_valid": np.ones((N, T), bool)}
    assert set(arrays) == set(SCENE_ARRAYS)
    g = zarr.open_group(str(path), mode="w")
    for name, value in arrays.items():
        g.create_array(name, data=value)
    return str(path)


def _tables() -> tuple[pl.DataFrame, pl.DataFrame]:
    metrics, steps = [], []
    t = np.arange(1, T + 1) * 0.1
    for run, (planner, select, agents, r) in RUNS.items():
        for i in range(N):
            status = STATUS.get((i, run), "ok")
            ade = ADE[i][0 if planner == "log_replay" else 1]
            metrics.append({"sample_id": f"s{i}", "sample_index": i, "run": run,
                            "planner": planner, "select": select, "agents": agents,
                            "replan_every": r, "status": status,
                            "progress": None if status != "ok" else 1.0 - ade / 10,
                            "ade": None if status != "ok" else ade,
                            "score": None if status != "ok" else 0.5,
                            "collision": None if status != "ok" else i == 1,
                            "offroad": None if status != "ok" else False,
                            "uncomfortable": None if status != "ok" else planner == "bc_mlp"})
            speed = 10.0 if planner == "log_replay" else 8.0
            steps += [{"sample_id": f"s{i}", "run": run, "step": 11 + k,
                       "x": speed * t[k], "y": 0.1 * i, "heading": 0.0, "speed": speed}
                      for k in range(T)]
    rollouts = pl.DataFrame(steps).sample(fraction=1.0, shuffle=True, seed=3)  # any order
    return pl.DataFrame(metrics), rollouts


def test_only_the_main_non_reactive_runs_that_ran_are_drawn():
    metrics, rollouts = _tables()
    rows = main_runs(metrics, CONFIG)
    assert set(rows["run"]) == {"log_replay|-|log|R10", "constant_velocity|-|log|R10"}
    assert (rows["status"] == "ok").all() and 3 not in rows["sample_index"].to_list()
    assert run_labels(rows) == {"log_replay|-|log|R10": "log replay",
                                "constant_velocity|-|log|R10": "constant velocity"}
    # scenes: most runs that ran, then the widest ADE spread, then store order
    assert choose_scenes(rows, 3) == [1, 0, 2]
    assert choose_scenes(rows, 2) == [1, 0]
    # a failed rollout is skipped even where the rollouts table holds steps for it
    tracks = rollout_tracks(rollouts, rows, 2, list(run_labels(rows)))
    assert list(tracks) == ["constant_velocity|-|log|R10"]
    track = tracks["constant_velocity|-|log|R10"]
    assert track.shape == (T, 4)
    np.testing.assert_allclose(track[:, 0], 8.0 * np.arange(1, T + 1) * 0.1)  # step order
    np.testing.assert_allclose(track[:, 1], 0.2)


def test_write_figures_writes_the_three_files(group, tmp_path):
    metrics, rollouts = _tables()
    names = write_figures(tmp_path, metrics, rollouts, group, CONFIG)
    assert names == ["rollouts.png", "rollout.gif", "metric_distributions.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)
    for name in ("rollouts.png", "metric_distributions.png"):
        image = Image.open(tmp_path / name)
        assert image.format == "PNG" and min(image.size) > 150
    rollouts_png = Image.open(tmp_path / "rollouts.png")
    assert rollouts_png.size[0] > rollouts_png.size[1]           # two panels side by side
    gif = Image.open(tmp_path / "rollout.gif")
    assert gif.format == "GIF" and gif.n_frames == T             # one frame per step, 10 fps
    assert gif.info["duration"] == 100
    assert (tmp_path / "rollout.gif").stat().st_size < 1_000_000
    frames = [np.asarray(f.convert("RGB"), np.int16) for f in ImageSequence.Iterator(gif)]
    assert np.abs(frames[0] - frames[-1]).sum() > 0              # the boxes move
    assert np.abs(frames[0] - frames[1]).mean() < np.abs(frames[0] - frames[-1]).mean()


def test_no_animation_and_nothing_that_ran(group, tmp_path):
    metrics, rollouts = _tables()
    names = write_figures(tmp_path / "a", *_mk(tmp_path / "a", metrics, rollouts), group,
                          {**CONFIG, "animation": False})
    assert names == ["rollouts.png", "metric_distributions.png"]
    failed = metrics.with_columns(pl.lit("no road edge in the map").alias("status"))
    assert write_figures(tmp_path / "b", *_mk(tmp_path / "b", failed, rollouts), group,
                         CONFIG) == []
    assert list((tmp_path / "b").iterdir()) == []


def _mk(path, *tables):
    path.mkdir()
    return tables


def test_each_panel_draws_the_map_the_log_and_every_rollout_where_it_went(group):
    metrics, rollouts = _tables()
    rows = main_runs(metrics, CONFIG)
    labels = run_labels(rows)
    scenes = read_scenes(group, [1, 2])
    tracks = {i: rollout_tracks(rollouts, rows, i, list(labels)) for i in (1, 2)}
    fig = rollouts_figure(scenes, tracks, labels, {1: "one", 2: "two"})
    axes = fig.axes
    assert [a.get_title() for a in axes] == ["one", "two"]
    for ax, i in zip(axes, (1, 2)):
        lanes, edges = (c.get_segments() for c in ax.collections[:2])
        assert len(lanes) == 1 and len(edges) == 2                 # the valid pieces only
        np.testing.assert_allclose(edges[1][:, 1], 6.0)
        agents = ax.collections[2].get_offsets()
        assert len(agents) == T and np.allclose(agents[:, 0], 20 + 5 * np.arange(1, 81) * 0.1)
        lines = [np.asarray(line.get_xydata()) for line in ax.lines]
        dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
        assert len(dashed) == 1
        np.testing.assert_allclose(dashed[0].get_xydata(), scenes[i]["future"], atol=1e-5)
        assert len(lines) == 1 + len(tracks[i])                    # the log, each rollout
        for run, track in tracks[i].items():
            assert any(np.allclose(xy, track[:, :2]) for xy in lines), run
        boxes = [np.asarray(p.get_xy())[:4].mean(0) for p in ax.patches]
        ends = sorted(tuple(np.round(t[-1, :2], 6)) for t in tracks[i].values())
        assert sorted(tuple(np.round(b, 6)) for b in boxes) == ends   # the box at 8 s
        x0, x1 = ax.get_xlim()
        assert x0 < 0 and x1 > 80 and ax.get_aspect() == 1.0
    assert len(tracks[2]) == 1                                     # its failed run: not drawn
