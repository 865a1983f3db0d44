"""Pipeline configuration: packaged defaults <- user TOML file <- ``--set stage.key=value``.

The schema is declarative. Every stage is a table of the packaged ``pipeline.toml`` and every
key's type is that of its default (bool, int, float, str, or an array of one of those; an
int is accepted where a float is expected and stored as a float, a bool is never a number).
:data:`CONSTRAINTS` adds value rules per ``"stage.key"``:

- ``choices``: allowed values (for an array: of each item);
- ``min`` / ``max``: inclusive bounds, ``above`` / ``below``: exclusive bounds (for an
  array: of each item);
- ``min_len``: minimum length of a string or an array.

Every violation is a :class:`ConfigError` whose ``str()`` is one line naming ``stage.key``,
the problem and where the value came from.
"""

from __future__ import annotations

import copy
import difflib
import functools
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from models.config import PRECISIONS, PREDICTIONS, PRESETS

DEFAULTS_RESOURCE = "pipeline.toml"

MAP_FEATURE_TYPES = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk",
                     "speed_bump", "driveway")
FUTURE_HORIZON_S = 8.0

CONSTRAINTS: dict[str, dict[str, Any]] = {
    "run.artifacts_root": {"min_len": 1},
    "run.workers": {"min": 0},
    "run.on_error": {"choices": ("fail", "skip")},
    "curate.min_displacement_m": {"min": 0.0},
    "curate.max_consecutive_invalid": {"min": 0},
    "curate.ego": {"choices": ("sdc", "tracks_to_predict")},
    "features.num_agents": {"min": 0},
    "features.agent_box_ahead_m": {"min": 0.0},
    "features.agent_box_behind_m": {"min": 0.0},
    "features.agent_box_side_m": {"min": 0.0},
    "features.num_map_polylines": {"min": 0},
    "features.points_per_polyline": {"min": 2},
    "features.map_feature_types": {"choices": MAP_FEATURE_TYPES, "min_len": 1},
    "features.parked_rule": {"choices": ("causal", "full_track")},
    "features.parked_speed_mps": {"min": 0.0},
    "features.map_polyline_max_length_m": {"min": 0.0},
    "features.parked_lane_offset_m": {"min": 0.0},
    "features.parked_misalign_rad": {"min": 0.0, "max": math.pi},
    "features.goal_route_offsets_s": {"above": 0.0, "max": FUTURE_HORIZON_S},
    "features.goal_endpoint_s": {"above": 0.0, "max": FUTURE_HORIZON_S},
    "features.samples_per_chunk": {"min": 1},
    "stats.robust_quantile": {"min": 0.0, "below": 0.5},
    "stats.fit_split": {"min_len": 1},
    "pca.n_components": {"min": 1},
    "pca.chunk_size": {"min": 1},
    "train.preset": {"choices": PRESETS},
    "train.prediction": {"choices": ("preset",) + PREDICTIONS},
    "train.ema_decay": {"min": -1.0, "below": 1.0},
    "train.noise_draws": {"min": 0},
    "train.latent_scale": {"min": 0.0},
    "train.metre_weighting": {"min": -1.0, "max": 1.0},
    "train.model": {"choices": ("diffusion", "bc_mlp")},
    "train.goal": {"choices": ("route", "endpoint", "none")},
    "train.goal_dropout": {"min": 0.0, "max": 1.0},
    "train.steps": {"min": 0},
    "train.batch_size": {"min": 0},
    "train.checkpoint_every": {"min": 0},
    "train.device": {"choices": ("auto", "cpu", "cuda")},
    "train.precision": {"choices": PRECISIONS},
    "train.prefetch": {"min": 0},
    "train.map_memory_share": {"above": 0.0, "max": 1.0},
    "train.dist_timeout_s": {"above": 0.0},
    "evaluate.experiment": {"choices": ("main", "sweep", "ablation", "guidance", "all")},
    "evaluate.split": {"min_len": 1},
    "evaluate.train_preset": {"choices": ("train",) + PRESETS},
    "evaluate.k": {"min": 1},
    "evaluate.k_womd": {"min": 1},
    "evaluate.sampler": {"choices": ("ddim", "ddpm")},
    "evaluate.num_steps": {"min": 1},
    "evaluate.sweep_steps": {"min": 1, "min_len": 1},
    "evaluate.eta": {"min": 0.0},
    "evaluate.init_noise_scale": {"above": 0.0},
    "evaluate.cfg_weight": {"min": 0.0},
    "evaluate.guidance_weights": {"min": 0.0, "min_len": 1},
    "evaluate.guidance_chosen": {"min": 0.0},
    "evaluate.guidance_collision": {"min": 0.0},
    "evaluate.guidance_offroad": {"min": 0.0},
    "evaluate.guidance_route": {"min": 0.0},
    "evaluate.guidance_comfort": {"min": 0.0},
    "evaluate.guidance_half_lane_width_m": {"above": 0.0},
    "evaluate.guidance_offroad_stride": {"min": 1, "max": 80},
    "evaluate.guidance_step_size": {"min": 0.0},
    "evaluate.guidance_inner_steps": {"min": 1},
    "evaluate.guidance_active_fraction": {"min": 0.0, "max": 1.0},
    "evaluate.guidance_max_step_m": {"above": 0.0},
    "evaluate.batch_scenes": {"min": 1},
    "evaluate.max_samples": {"min": 0},
    "evaluate.fanout_scenes": {"min": 0},
    "evaluate.guidance_mixes": {"choices": ("all", "no_oracle"), "min_len": 1},
    "simulate.split": {"min_len": 1},
    "simulate.max_samples": {"min": 0},
    "simulate.planners": {"choices": ("log_replay", "constant_velocity", "bc_mlp", "diffusion",
                                      "diffusion_guided"), "min_len": 1},
    "simulate.safety_stop": {"choices": ("constant_velocity", "bc_mlp", "diffusion",
                                         "diffusion_guided")},
    "simulate.select": {"choices": ("cost", "medoid"), "min_len": 1},
    "simulate.agents": {"choices": ("log", "idm"), "min_len": 1},
    "simulate.goals_past_log": {"choices": ("constant_velocity", "none")},
    "simulate.replan_every": {"min": 1, "max": 80},
    "simulate.replan_sweep": {"min": 1, "max": 80},
    "simulate.k": {"min": 1},
    "simulate.num_steps": {"min": 1},
    "simulate.guidance_weight": {"min": 0.0},
    "simulate.guidance_costs": {"choices": ("all", "no_oracle")},
    "simulate.guidance_active_fraction": {"min": 0.0, "max": 1.0},
    "simulate.train_preset": {"choices": ("train",) + PRESETS},
    "simulate.batch_scenes": {"min": 1},
    "simulate.figure_scenes": {"min": 0},
}

# Keys that were renamed: using the old name is an error that names the new one.
RENAMED = {"evaluate.guidance_weight": "evaluate.cfg_weight (classifier-free goal guidance; "
                                       "cost guidance is evaluate.guidance_*)"}

_TYPE_NAMES = {bool: "boolean", int: "integer", float: "float", str: "string",
               list: "array", dict: "table"}


class ConfigError(Exception):
    """A bad configuration; ``str()`` is one line naming ``stage.key`` (CLI exit code 2)."""


@functools.cache
def _defaults_cached() -> dict[str, dict[str, Any]]:
    text = resources.files("pipelines").joinpath(DEFAULTS_RESOURCE).read_text(encoding="utf-8")
    return tomllib.loads(text)


def defaults() -> dict[str, dict[str, Any]]:
    """The packaged defaults (a fresh copy): ``{stage: {key: value}}``."""
    return copy.deepcopy(_defaults_cached())


def stages() -> list[str]:
    """Stage (table) names of the packaged defaults, in file order."""
    return list(_defaults_cached())


def _describe(value: Any) -> str:
    name = _TYPE_NAMES.get(type(value), type(value).__name__)
    if isinstance(value, bool):
        return f"{name} {str(value).lower()}"
    if isinstance(value, (list, dict)):
        return name
    return f"{name} {value!r}"


def _kind(default: Any) -> str:
    return _TYPE_NAMES[type(default)]


def _check_scalar(value: Any, default: Any, rules: Mapping[str, Any], name: str,
                  source: str) -> Any:
    def fail(problem: str) -> ConfigError:
        return ConfigError(f"{name}: {problem} ({source})")

    want = type(default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not want:
        article = "an" if _kind(default)[0] in "aeiou" else "a"
        raise fail(f"expected {article} {_kind(default)}, got {_describe(value)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise fail(f"must be a finite number, got {value!r}")
    if "choices" in rules and value not in rules["choices"]:
        allowed = ", ".join(repr(c) for c in rules["choices"])
        raise fail(f"must be one of {allowed}, got {value!r}")
    if "min" in rules and value < rules["min"]:
        raise fail(f"must be >= {rules['min']!r}, got {value!r}")
    if "max" in rules and value > rules["max"]:
        raise fail(f"must be <= {rules['max']!r}, got {value!r}")
    if "above" in rules and value <= rules["above"]:
        raise fail(f"must be > {rules['above']!r}, got {value!r}")
    if "below" in rules and value >= rules["below"]:
        raise fail(f"must be < {rules['below']!r}, got {value!r}")
    if "min_len" in rules and isinstance(value, str) and len(value) < rules["min_len"]:
        raise fail(f"must have at least {rules['min_len']} character(s), got {value!r}")
    return value


def _unknown_stage(stage: str, known: Iterable[str], source: str) -> ConfigError:
    known = list(known)
    close = difflib.get_close_matches(stage, known, n=1)
    hint = f"did you mean {close[0]}?" if close else f"known stages: {', '.join(known)}"
    return ConfigError(f"{stage}: unknown stage; {hint} ({source})")


def check_value(stage: str, key: str, value: Any, source: str = "value") -> Any:
    """Validate one value against the schema; returns it normalised (int -> float where a
    float is expected). Raises ConfigError."""
    known = _defaults_cached()
    if stage not in known:
        raise _unknown_stage(stage, known, source)
    section = known[stage]
    name = f"{stage}.{key}"
    if key not in section and name in RENAMED:
        raise ConfigError(f"{name}: renamed to {RENAMED[name]} ({source})")
    if key not in section:
        close = difflib.get_close_matches(key, list(section), n=1)
        if close:
            hint = f"did you mean {close[0]}?"
        elif section:
            hint = f"known keys: {', '.join(section)}"
        else:
            hint = f"[{stage}] takes no parameters"
        raise ConfigError(f"{name}: unknown key; {hint} ({source})")
    default = section[key]
    rules = CONSTRAINTS.get(name, {})
    if not isinstance(default, list):
        return _check_scalar(value, default, rules, name, source)
    if not isinstance(value, list):
        raise ConfigError(f"{name}: expected an array of {_kind(default[0])}s, got "
                          f"{_describe(value)} ({source})")
    if len(value) < rules.get("min_len", 0):
        raise ConfigError(f"{name}: must have at least {rules['min_len']} item(s), got "
                          f"{len(value)} ({source})")
    item_rules = {k: v for k, v in rules.items() if k != "min_len"}
    return [_check_scalar(v, default[0], item_rules, f"{name}[{i}]", source)
            for i, v in enumerate(value)]


def _apply_table(config: dict[str, dict[str, Any]], table: Mapping[str, Any],
                 source: str) -> None:
    known = _defaults_cached()
    for stage, section in table.items():
        if stage not in known:
            raise _unknown_stage(stage, known, source)
        if not isinstance(section, dict):
            raise ConfigError(f"{stage}: expected a table [{stage}] of parameters, got "
                              f"{_describe(section)} ({source})")
        for key, value in section.items():
            config[stage][key] = check_value(stage, key, value, source)


def parse_override(item: str) -> tuple[str, str, Any]:
    """``"stage.key=value"`` -> (stage, key, value). The value is read as a TOML value
    (``2``, ``1.5``, ``true``, ``["lane"]``, ``"x"``), else taken as a bare string."""
    lhs, eq, raw = item.partition("=")
    stage, dot, key = lhs.strip().partition(".")
    if not eq or not dot or not stage or not key.strip():
        raise ConfigError(f"--set {item}: expected STAGE.KEY=VALUE")
    key, raw = key.strip(), raw.strip()
    try:
        value: Any = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    default = _defaults_cached().get(stage, {}).get(key)
    if isinstance(default, str) and not isinstance(value, (str, list, dict)):
        value = raw  # e.g. a folder named 2024 for a string key
    return stage, key, value


def load_config(path: str | Path | None = None,
                overrides: Iterable[str] = ()) -> dict[str, dict[str, Any]]:
    """Resolved configuration ``{stage: {key: value}}``: defaults <- the TOML file at ``path``
    (any subset of tables and keys) <- ``overrides`` (``"stage.key=value"`` strings, applied
    in order). Raises ConfigError with a one-line message."""
    config = defaults()
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"cannot read config file {p}: {getattr(e, 'strerror', None) or e}"
                              ) from None
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            msg = " ".join(str(e).split())
            raise ConfigError(f"{p}: invalid TOML: {msg}") from None
        _apply_table(config, table, f"in {p}")
    for item in overrides:
        stage, key, value = parse_override(item)
        config[stage][key] = check_value(stage, key, value, f"from --set {item}")
    return config


def stage_config(config: Mapping[str, Mapping[str, Any]], stage: str) -> dict[str, Any]:
    """One stage's resolved section (a copy): what its manifest records and fingerprints."""
    if stage not in config:
        raise _unknown_stage(stage, config, "stage_config")
    return copy.deepcopy(dict(config[stage]))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON escapes are valid TOML basic strings
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {type(v).__name__} as TOML")


def to_toml(config: Mapping[str, Mapping[str, Any]]) -> str:
    """The resolved configuration as TOML (``load_config`` of it gives it back)."""
    parts = []
    for stage, section in config.items():
        lines = [f"[{stage}]"] + [f"{k} = {_toml_value(v)}" for k, v in section.items()]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"
