"""Configuration: packaged defaults, file and --set merging, one-line errors."""

from __future__ import annotations

import re
import tomllib
from importlib import resources

import pytest

from pipelines import config as cfgmod
from pipelines.artifacts import fingerprint
from pipelines.config import (CONSTRAINTS, ConfigError, defaults, load_config,
                              parse_override, stage_config, to_toml)

PAPER = {
    "run": {"artifacts_root": "artifacts", "workers": 0, "on_error": "fail"},
    "curate": {"min_displacement_m": 1.0, "max_consecutive_invalid": 4, "ego": "sdc",
               "require_valid_at_current": True},
    "features": {"num_agents": 16, "agent_box_ahead_m": 80.0, "agent_box_behind_m": 15.0,
                 "agent_box_side_m": 30.0, "num_map_polylines": 64, "points_per_polyline": 10,
                 "map_feature_types": ["lane", "road_edge"], "map_polyline_max_length_m": 20.0,
                 "parked_rule": "causal", "parked_speed_mps": 0.5, "parked_lane_offset_m": 1.5,
                 "parked_misalign_rad": 0.5236,
                 "goal_route_offsets_s": [1.0, 2.0, 3.0, 4.0, 5.0],
                 "goal_endpoint_s": 8.0, "samples_per_chunk": 64},
    "stats": {"fit_split": "training", "robust_quantile": 0.0},
    "pca": {"n_components": 16, "whiten": True, "chunk_size": 65536},
    "latents": {},
    # "tuned": the paper's architecture and optimisation with the method levers chosen on
    # validation; `train.preset = "paper"` is the paper's method exactly (test_models_*)
    "train": {"preset": "tuned", "model": "diffusion", "goal": "route", "goal_dropout": 0.1,
              "steps": 0, "batch_size": 0, "checkpoint_every": 0, "prediction": "preset",
              "latent_scale": 0.0, "metre_weighting": -1.0, "ema_decay": -1.0, "noise_draws": 0,
              "seed": 0, "precision": "auto", "compile": False, "prefetch": 2,
              "map_memory_share": 0.5, "map_spill_dir": "", "dist_timeout_s": 600.0,
              "complete_only": True,
              "device": "auto", "selection": ""},
    "evaluate": {"experiment": "all", "split": "validation", "train_preset": "train",
                 "models": "", "k": 20, "k_womd": 6, "sampler": "ddim", "num_steps": 100,
                 "sweep_steps": [10, 20, 50, 100, 200], "eta": 0.0, "clip_sample": True,
                 "init_noise_scale": 0.8, "cfg_weight": 0.0,
                 "guidance_weights": [0.0, 0.25, 1.0, 4.0, 16.0],
                 "guidance_mixes": ["all", "no_oracle"], "guidance_chosen": 4.0,
                 "guidance_collision": 1.0, "guidance_offroad": 1.0, "guidance_route": 0.25,
                 "guidance_comfort": 0.01, "guidance_half_lane_width_m": 1.5,
                 "guidance_offroad_stride": 8,
                 "guidance_step_size": 0.005, "guidance_inner_steps": 1,
                 "guidance_active_fraction": 0.1, "guidance_max_step_m": 3.0, "seed": 0,
                 "batch_scenes": 64, "max_samples": 0, "fanout_scenes": 3, "selection": ""},
    # closed loop (not in the paper): every planner, both agent modes, replanning each 1 s
    "simulate": {"split": "validation", "max_samples": 0,
                 "planners": ["log_replay", "constant_velocity", "bc_mlp", "diffusion",
                              "diffusion_guided"],
                 "select": ["cost", "medoid"],
                 "safety_stop": ["bc_mlp", "diffusion", "diffusion_guided"],
                 "goals_past_log": "constant_velocity",
                 "agents": ["log", "idm"], "replan_every": 10,
                 "replan_sweep": [5, 20], "k": 16, "num_steps": 20, "seed": 0,
                 "guidance_weight": 4.0, "guidance_costs": "no_oracle",
                 "guidance_active_fraction": 0.2,
                 "train_preset": "train", "models": "",
                 "batch_scenes": 64, "figure_scenes": 3, "animation": True},
}


def test_packaged_defaults_reproduce_the_paper():
    assert load_config(None, []) == PAPER
    assert defaults() == PAPER
    assert cfgmod.stages() == ["run", "curate", "features", "stats", "pca", "latents", "train",
                               "evaluate", "simulate"]
    for stage in PAPER:
        for key, value in PAPER[stage].items():
            assert type(load_config()[stage][key]) is type(value), f"{stage}.{key}"


def test_every_parameter_is_commented_and_every_constraint_names_a_parameter():
    text = resources.files("pipelines").joinpath("pipeline.toml").read_text()
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if re.match(r"^[a-z_]+ = ", line):
            assert lines[i - 1].startswith("#"), f"no comment above {line!r}"
    for name in CONSTRAINTS:
        stage, key = name.split(".")
        assert key in PAPER[stage], name
    for stage, section in PAPER.items():
        for key, value in section.items():
            if isinstance(value, list):
                assert value, f"{stage}.{key}: a list default must be non-empty (item type)"


def test_defaults_are_fresh_copies():
    a = load_config()
    a["features"]["map_feature_types"].append("road_edge")
    a["curate"]["ego"] = "x"
    assert load_config() == PAPER
    section = stage_config(PAPER, "features")
    section["goal_route_offsets_s"].clear()
    assert PAPER["features"]["goal_route_offsets_s"] == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_file_then_overrides(tmp_path):
    user = tmp_path / "my.toml"
    user.write_text('pca.n_components = 8\n'
                    '[curate]\nmin_displacement_m = 2\nego = "tracks_to_predict"\n'
                    '[features]\nmap_feature_types = ["lane", "road_edge"]\n')
    cfg = load_config(user, [])
    assert cfg["curate"] == {**PAPER["curate"], "min_displacement_m": 2.0,
                             "ego": "tracks_to_predict"}
    assert type(cfg["curate"]["min_displacement_m"]) is float  # int accepted, stored as float
    assert cfg["features"]["map_feature_types"] == ["lane", "road_edge"]
    assert cfg["pca"] == {**PAPER["pca"], "n_components": 8}  # dotted keys work too
    assert cfg["stats"] == PAPER["stats"]
    cfg = load_config(str(user), ["curate.min_displacement_m=3.5", "curate.ego=sdc",
                                  "curate.min_displacement_m = 4", "run.workers=2",
                                  "pca.whiten=false", "run.artifacts_root=/data/art facts"])
    assert cfg["curate"]["min_displacement_m"] == 4.0  # the last --set wins
    assert cfg["curate"]["ego"] == "sdc"  # --set beats the file
    assert cfg["run"] == {"artifacts_root": "/data/art facts", "workers": 2, "on_error": "fail"}
    assert cfg["pca"]["whiten"] is False


def test_int_and_float_spellings_give_one_fingerprint():
    a = stage_config(load_config(None, ["curate.min_displacement_m=2"]), "curate")
    b = stage_config(load_config(None, ["curate.min_displacement_m=2.0"]), "curate")
    assert a == b
    assert fingerprint("curate", 1, a, {}) == fingerprint("curate", 1, b, {})
    c = stage_config(load_config(None, ["curate.min_displacement_m=2.5"]), "curate")
    assert fingerprint("curate", 1, c, {}) != fingerprint("curate", 1, a, {})


def test_parse_override_values():
    assert parse_override("curate.ego=sdc") == ("curate", "ego", "sdc")
    assert parse_override('curate.ego="sdc"') == ("curate", "ego", "sdc")
    assert parse_override("curate.max_consecutive_invalid=7") == (
        "curate", "max_consecutive_invalid", 7)
    assert parse_override("features.goal_route_offsets_s=[1, 2.5]") == (
        "features", "goal_route_offsets_s", [1, 2.5])
    assert parse_override("pca.whiten=true") == ("pca", "whiten", True)
    assert parse_override("run.artifacts_root=2024") == ("run", "artifacts_root", "2024")
    assert parse_override("run.artifacts_root=") == ("run", "artifacts_root", "")
    assert parse_override("curate.ego=a=b") == ("curate", "ego", "a=b")


BAD = [
    (["curate.min_displacement_m=-1"],
     "curate.min_displacement_m: must be >= 0.0, got -1.0 "
     "(from --set curate.min_displacement_m=-1)"),
    (["curate.max_consecutive_invalid=-2"],
     "curate.max_consecutive_invalid: must be >= 0, got -2 "
     "(from --set curate.max_consecutive_invalid=-2)"),
    (["run.workers=-1"], "run.workers: must be >= 0, got -1 (from --set run.workers=-1)"),
    (["curate.min_displacment_m=1"],
     "curate.min_displacment_m: unknown key; did you mean min_displacement_m? "
     "(from --set curate.min_displacment_m=1)"),
    (["pca.zzz=1"],
     "pca.zzz: unknown key; known keys: n_components, whiten, chunk_size (from --set pca.zzz=1)"),
    (["latents.batch=1"],
     "latents.batch: unknown key; [latents] takes no parameters (from --set latents.batch=1)"),
    (["curat.ego=sdc"], "curat: unknown stage; did you mean curate? (from --set curat.ego=sdc)"),
    (["optim.lr=1"],
     "optim: unknown stage; known stages: run, curate, features, stats, pca, latents, train, "
     "evaluate, simulate (from --set optim.lr=1)"),
    (["train.lr=1"],
     "train.lr: unknown key; known keys: preset, model, goal, goal_dropout, steps, batch_size, "
     "checkpoint_every, prediction, latent_scale, metre_weighting, ema_decay, noise_draws, seed, precision, compile, prefetch, map_memory_share, "
     "map_spill_dir, dist_timeout_s, complete_only, device, selection (from --set train.lr=1)"),
    (["curate.min_displacement_m=abc"],
     "curate.min_displacement_m: expected a float, got string 'abc' "
     "(from --set curate.min_displacement_m=abc)"),
    (["curate.min_displacement_m=true"],
     "curate.min_displacement_m: expected a float, got boolean true "
     "(from --set curate.min_displacement_m=true)"),
    (["curate.max_consecutive_invalid=4.5"],
     "curate.max_consecutive_invalid: expected an integer, got float 4.5 "
     "(from --set curate.max_consecutive_invalid=4.5)"),
    (["features.num_agents=true"],
     "features.num_agents: expected an integer, got boolean true "
     "(from --set features.num_agents=true)"),
    (["curate.require_valid_at_current=1"],
     "curate.require_valid_at_current: expected a boolean, got integer 1 "
     "(from --set curate.require_valid_at_current=1)"),
    (["curate.ego=ego"],
     "curate.ego: must be one of 'sdc', 'tracks_to_predict', got 'ego' "
     "(from --set curate.ego=ego)"),
    (["features.parked_rule=future"],
     "features.parked_rule: must be one of 'causal', 'full_track', got 'future' "
     "(from --set features.parked_rule=future)"),
    (["run.on_error=ignore"],
     "run.on_error: must be one of 'fail', 'skip', got 'ignore' "
     "(from --set run.on_error=ignore)"),
    (['features.map_feature_types=["lane", "roads"]'],
     "features.map_feature_types[1]: must be one of 'lane', 'road_line', 'road_edge', "
     "'stop_sign', 'crosswalk', 'speed_bump', 'driveway', got 'roads' "
     "(from --set features.map_feature_types=[\"lane\", \"roads\"])"),
    (["features.map_feature_types=[]"],
     "features.map_feature_types: must have at least 1 item(s), got 0 "
     "(from --set features.map_feature_types=[])"),
    (["features.map_feature_types=lane"],
     "features.map_feature_types: expected an array of strings, got string 'lane' "
     "(from --set features.map_feature_types=lane)"),
    (["features.goal_route_offsets_s=[1.0, 9.0]"],
     "features.goal_route_offsets_s[1]: must be <= 8.0, got 9.0 "
     "(from --set features.goal_route_offsets_s=[1.0, 9.0])"),
    (["features.goal_endpoint_s=0"],
     "features.goal_endpoint_s: must be > 0.0, got 0.0 (from --set features.goal_endpoint_s=0)"),
    (["stats.robust_quantile=0.5"],
     "stats.robust_quantile: must be < 0.5, got 0.5 (from --set stats.robust_quantile=0.5)"),
    (["pca.n_components=0"],
     "pca.n_components: must be >= 1, got 0 (from --set pca.n_components=0)"),
    (["curate.min_displacement_m=nan"],
     "curate.min_displacement_m: must be a finite number, got nan "
     "(from --set curate.min_displacement_m=nan)"),
    (["run.artifacts_root="],
     "run.artifacts_root: must have at least 1 character(s), got '' "
     "(from --set run.artifacts_root=)"),
    (["evaluate.guidance_weight=1"],  # the classifier-free weight's old name
     "evaluate.guidance_weight: renamed to evaluate.cfg_weight (classifier-free goal guidance; "
     "cost guidance is evaluate.guidance_*) (from --set evaluate.guidance_weight=1)"),
    (["curate"], "--set curate: expected STAGE.KEY=VALUE"),
    (["curate=1"], "--set curate=1: expected STAGE.KEY=VALUE"),
    (["curate.=1"], "--set curate.=1: expected STAGE.KEY=VALUE"),
]


@pytest.mark.parametrize("overrides,message", BAD, ids=[b[0][0] for b in BAD])
def test_override_errors_are_exact_one_liners(overrides, message):
    with pytest.raises(ConfigError) as ei:
        load_config(None, overrides)
    assert str(ei.value) == message
    assert "\n" not in str(ei.value)


def test_file_errors(tmp_path):
    f = tmp_path / "bad.toml"
    cases = [
        ("[curate]\nmin_displacement_m = -0.5\n",
         f"curate.min_displacement_m: must be >= 0.0, got -0.5 (in {f})"),
        ("[featurs]\nnum_agents = 8\n",
         f"featurs: unknown stage; did you mean features? (in {f})"),
        ("[features]\nnum_agent = 8\n",
         f"features.num_agent: unknown key; did you mean num_agents? (in {f})"),
        ('[pca]\nn_components = "16"\n',
         f"pca.n_components: expected an integer, got string '16' (in {f})"),
        ("curate = 3\n",
         f"curate: expected a table [curate] of parameters, got integer 3 (in {f})"),
        ("[curate]\nego = [\"sdc\"]\n", f"curate.ego: expected a string, got array (in {f})"),
    ]
    for text, message in cases:
        f.write_text(text)
        with pytest.raises(ConfigError) as ei:
            load_config(f, [])
        assert str(ei.value) == message
    f.write_text("[curate]\nmin_displacement_m = \n")
    with pytest.raises(ConfigError) as ei:
        load_config(f, [])
    assert str(ei.value).startswith(f"{f}: invalid TOML: ") and "line 2" in str(ei.value)
    assert "\n" not in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "missing.toml", [])
    assert str(ei.value) == f"config file not found: {tmp_path / 'missing.toml'}"
    # an override is applied after the file and can fix nothing the file broke
    f.write_text("[curate]\nego = \"bad\"\n")
    with pytest.raises(ConfigError, match=r"^curate\.ego: must be one of .* \(in "):
        load_config(f, ["curate.ego=sdc"])


def test_stage_config_and_toml_round_trip(tmp_path):
    cfg = load_config(None, ["features.map_feature_types=[\"lane\", \"crosswalk\"]",
                             "run.artifacts_root=C:\\\\x \"y\""])
    assert stage_config(cfg, "curate") == PAPER["curate"]
    assert stage_config(cfg, "latents") == {}
    with pytest.raises(ConfigError, match=r"^evaluat: unknown stage; did you mean "):
        stage_config({"evaluate": {}}, "evaluat")
    text = to_toml(cfg)
    assert tomllib.loads(text) == cfg
    f = tmp_path / "resolved.toml"
    f.write_text(text)
    assert load_config(f, []) == cfg
