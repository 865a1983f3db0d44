"""The closed-loop runs of `pipelines run simulate`: one SimRun per (planner, selection
rule, agents, replan period) rolled out on every scored scene."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

PLANNERS = ("log_replay", "constant_velocity", "bc_mlp", "diffusion", "diffusion_guided")
"""`simulate.planners` values: the expert (the log, through the tracker), constant velocity,
BC-MLP, diffusion, diffusion with the no-oracle cost guidance."""
DIFFUSION = ("diffusion", "diffusion_guided")
VARIANT = {"bc_mlp": "bc_mlp", "diffusion": "diffusion_route",
           "diffusion_guided": "diffusion_route"}
"""The train.VARIANTS model each learned planner runs."""


@dataclass(frozen=True)
class SimRun:
    """One closed-loop configuration; `select` is the diffusion rule ("-" otherwise); `stop`:
    the planner's plans go through the safety stop (``sim.planners.with_safety_stop``)."""

    planner: str
    select: str
    agents: str
    replan_every: int
    stop: bool = False

    @property
    def key(self) -> str:
        stop = "|stop" if self.stop else ""
        return f"{self.planner}|{self.select}|{self.agents}|R{self.replan_every}{stop}"

    @property
    def variant(self) -> str | None:
        return VARIANT.get(self.planner)

    @property
    def label(self) -> str:
        rule = f" ({self.select})" if self.select != "-" else ""
        stop = " + safety stop" if self.stop else ""
        return self.planner.replace("_", " ") + rule + stop


def sim_runs(config: dict[str, Any]) -> dict[str, list[SimRun]]:
    """{experiment: [SimRun]}: "main" (every planner, diffusion with each selection rule and
    guided diffusion with the first, under each agents mode, R = replan_every; then, under the
    first agents mode, each planner of `safety_stop` again with the safety stop, diffusion's
    with the first rule) and "replan" (BC-MLP and diffusion with the first rule, the first
    agents mode, at each period of replan_sweep, R included)."""
    r, rules = config["replan_every"], list(dict.fromkeys(config["select"]))
    main = []
    for agents in dict.fromkeys(config["agents"]):
        for p in dict.fromkeys(config["planners"]):
            chosen = rules if p == "diffusion" else rules[:1] if p in DIFFUSION else ["-"]
            main += [SimRun(p, s, agents, r) for s in chosen]
    first = config["agents"][0]
    main += [SimRun(p, rules[0] if p in DIFFUSION else "-", first, r, stop=True)
             for p in dict.fromkeys(config.get("safety_stop", [])) if p in config["planners"]]
    sweep = [SimRun(p, rules[0] if p in DIFFUSION else "-", first, period)
             for p in ("bc_mlp", "diffusion") if p in config["planners"]
             for period in sorted({r, *config["replan_sweep"]})]
    return {"main": main, "replan": sweep}


def all_runs(plan: dict[str, list[SimRun]]) -> list[SimRun]:
    """Every distinct run of the plan, in plan order."""
    return list(dict.fromkeys(r for runs in plan.values() for r in runs))
