"""pipelines.evaluation.tables on hand-made summary rows: the collision-or-off-road share is
the union (a plan doing both counts once), the guidance experiment has a table per cost mix
and its headline comes from the mix with no oracle input; older rows without a column read
"-"."""

from __future__ import annotations

import polars as pl
import pytest

from pipelines.evaluation.runs import RunSpec, experiments
from pipelines.evaluation.tables import (guidance_headline, guidance_rows, guidance_table,
                                         guidance_tables, maneuver_table, safety_line,
                                         safety_tables)
from pipelines.config import load_config

ROUTE = RunSpec("diffusion", "diffusion_route", "route", "use", "ddim", 5)


def _row(run: RunSpec, k: int, collision: float, offroad: float, either: float | None,
         min_ade: float, ms: float) -> dict:
    row = {"method": run.method, "goal": run.goal, "sampler": run.sampler,
           "num_steps": run.num_steps, "k": k, "n": 10, "guidance": run.guidance,
           "guidance_costs": run.guidance_costs, "min_ade": min_ade, "min_fde": 2 * min_ade,
           "collision_rate": collision, "offroad_rate": offroad, "uncomfortable_rate": 0.0,
           "collision_best": collision, "offroad_best": offroad, "agent_near_path": 0.5,
           "ms_per_scene": ms}
    if either is not None:
        row |= {"collision_or_offroad_rate": either, "collision_or_offroad_best": either}
    return row


def _guidance() -> tuple[list[str], dict[str, dict]]:
    """Unguided: 0.3 collide, 0.2 off-road, 0.4 either (0.1 both); w = 4 with every cost and
    with the no-oracle costs."""
    unguided = ROUTE
    full = RunSpec(**{**ROUTE.__dict__, "guidance": 4.0, "costs": "all"})
    safe = RunSpec(**{**ROUTE.__dict__, "guidance": 4.0, "costs": "no_oracle"})
    runs = {f"{unguided.key}|4": _row(unguided, 4, 0.3, 0.2, 0.4, 1.0, 10.0),
            f"{full.key}|4": _row(full, 4, 0.1, 0.1, 0.15, 0.8, 30.0),
            f"{safe.key}|4": _row(safe, 4, 0.1, 0.1, 0.2, 1.1, 25.0)}
    return [unguided.key, full.key, safe.key], runs


def test_the_plan_runs_each_weight_with_each_mix():
    config = load_config(None, ["evaluate.guidance_weights=[0, 1, 4]"])["evaluate"]
    runs = experiments(config)["guidance"]
    assert [(r.guidance, r.guidance_costs) for r in runs] == [
        (0.0, "none"), (1.0, "all"), (4.0, "all"), (1.0, "no_oracle"), (4.0, "no_oracle")]
    assert len({r.key for r in runs}) == 5
    assert runs[2].key == ROUTE.key.replace("|5", "|100") + "|guided 4"  # the old key
    config = load_config(None, ["evaluate.guidance_mixes=[\"no_oracle\"]"])["evaluate"]
    assert {r.guidance_costs for r in experiments(config)["guidance"]} == {"none", "no_oracle"}


def test_guidance_rows_use_the_union_not_the_sum():
    keys, runs = _guidance()
    base, guided = guidance_rows(keys, runs, 4, "all")
    assert base["unsafe"] == 0.4 and base["collision_rate"] + base["offroad_rate"] == 0.5
    assert guided["unsafe"] == 0.15 and guided["d_unsafe"] == pytest.approx(0.15 / 0.4 - 1)
    assert guided["d_min_ade"] == pytest.approx(-0.2) and guided["time_ratio"] == 3.0
    base, guided = guidance_rows(keys, runs, 4, "no_oracle")
    assert guided["guidance_costs"] == "no_oracle" and guided["unsafe"] == 0.2


def test_a_table_per_mix_and_the_headline_from_the_no_oracle_mix():
    keys, runs = _guidance()
    text = guidance_tables(keys, runs, 4, 4.0)
    assert text.count("## guidance") == 2
    all_costs, no_oracle = text.split("## guidance")[1:]
    assert all_costs.startswith(", all costs (the route cost reads the oracle goal)")
    assert no_oracle.startswith(", no oracle input (collision, off-road, comfort)")
    assert "| collision or off-road |" in all_costs and "collision + off-road" not in text
    assert "| 4 * | 0.800 |" in all_costs and "| -62.5% | 3.00x |" in all_costs
    assert "| 4 * | 1.100 |" in no_oracle and "| -50.0% | 2.50x |" in no_oracle
    line = guidance_headline(keys, runs, 4, 4.0)
    assert line == ("guidance  no oracle input (collision, off-road, comfort), K = 4: at w = 4 "
                    "collision or off-road 0.200 against 0.400 unguided (-50.0%), minADE "
                    "1.100 m against 1.000 m (+10.0%), 2.50x the time per scene")
    assert line in text
    only_all = [k for k in keys if not k.endswith("no_oracle")]
    assert "all costs (the route cost reads the oracle goal)" in guidance_headline(
        only_all, runs, 4, 4.0)
    assert "w = 1 was not scored" in guidance_headline(keys, runs, 4, 1.0)
    assert "the chosen weight is 0 (unguided)" in guidance_headline(keys, runs, 4, 0.0)


def test_rows_without_the_union_column_read_a_dash():
    """A summary written before collision_or_offroad_* existed, and a benchmark's rows (no
    guidance_costs: every guided row is the full mix)."""
    keys, runs = _guidance()
    old = {key: {c: v for c, v in row.items() if not c.startswith("collision_or")
                 and c != "guidance_costs"} for key, row in runs.items()}
    keys = keys[:2]
    table = guidance_table(keys, old, 4, 4.0)
    rows = [line for line in table.splitlines() if line.startswith("| 4 *")]
    assert len(rows) == 1 and "| 0.100 | 0.100 | - | 0.000 |" in rows[0]  # the share
    assert rows[0].endswith("| - | 30.0 | -20.0% | - | 3.00x |")          # and its change
    assert "collision or off-road - against -" in guidance_headline(keys, old, 4, 4.0)
    experiments_ = {"main": [keys[0]]}
    assert "| 0.300 | 0.300 | 0.200 | 0.200 | - | - |" in safety_tables(experiments_, old, [4])
    assert "diffusion 0.300/0.200/-/0.000" in safety_line(experiments_, old, 4)
    assert "diffusion 0.300/0.200/0.400/0.000" in safety_line(experiments_, runs, 4)
    assert "| 0.400 | 0.400 |" in safety_tables(experiments_, runs, [4])


def test_the_maneuver_table_keeps_guided_runs_apart():
    frame = pl.DataFrame({"k": [4] * 4, "method": ["diffusion"] * 4, "goal": ["route"] * 4,
                          "sampler": ["ddim"] * 4, "num_steps": [5] * 4,
                          "guidance": [0.0, 4.0, 4.0, 0.0],
                          "guidance_costs": ["none", "all", "no_oracle", "none"],
                          "maneuver": ["left"] * 4, "min_ade": [1.0, 2.0, 4.0, 3.0]})
    lines = [x for x in maneuver_table(frame, 4).splitlines() if x.startswith("| diffusion")]
    assert lines == ["| diffusion | route | 5 | - | left | 2 | 2.000 |",
                     "| diffusion | route | 5 | w = 4.0 (all) | left | 1 | 2.000 |",
                     "| diffusion | route | 5 | w = 4.0 (no_oracle) | left | 1 | 4.000 |"]
