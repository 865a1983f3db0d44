"""The evaluated configurations: one RunSpec per scored run, the experiments' plans, and the
cost-guidance mixes of the guidance experiment."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from models.guidance import GuidanceConfig

GUIDANCE_MIXES = {
    "all": "every cost (collision, off-road, comfort, and the route cost, which reads the "
           "oracle goal: the logged future at +1..+5 s)",
    "no_oracle": "the costs that use no oracle input (collision, off-road, comfort; route "
                 "weight 0)",
}
"""`evaluate.guidance_mixes` values: which costs the guided runs use."""
UNGUIDED = "none"
"""The `guidance_costs` of a run without cost guidance (w = 0)."""


@dataclass(frozen=True)
class RunSpec:
    """One evaluated configuration. `variant` names the train.VARIANTS model (None: CV);
    `costs`: the guidance mix (GUIDANCE_MIXES) of a guided run (guidance > 0)."""

    method: str
    variant: str | None
    goal: str          # the goal given at inference, as reported
    goal_mode: str     # "use", "drop" (no-goal embedding), "zero" (zeroed goal embedding)
    sampler: str
    num_steps: int
    guidance: float = 0.0  # the cost-guidance weight w (0: unguided)
    costs: str = "all"

    @property
    def key(self) -> str:
        key = f"{self.method}|{self.variant}|{self.goal}|{self.sampler}|{self.num_steps}"
        if not self.guidance:
            return key
        return key + f"|guided {self.guidance:g}" + ("" if self.costs == "all"
                                                     else f" {self.costs}")

    @property
    def guidance_costs(self) -> str:
        """The mix of a guided run, UNGUIDED for every other."""
        return self.costs if self.guidance else UNGUIDED


def experiments(config: dict[str, Any]) -> dict[str, list[RunSpec]]:
    """{experiment: [RunSpec]} of the `[evaluate]` section (DDPM runs have num_steps 0:
    the model's T, set once the models are known)."""
    s = config["sampler"]
    n = config["num_steps"] if s == "ddim" else 0
    route = RunSpec("diffusion", "diffusion_route", "route", "use", s, n)
    weights = sorted(set(config["guidance_weights"]) - {0.0})
    mixes = list(dict.fromkeys(config["guidance_mixes"]))
    plan = {
        "main": [RunSpec("ground_truth", None, "-", "use", "-", 0),
                 RunSpec("constant_velocity", None, "none", "use", "-", 0),
                 RunSpec("bc_mlp", "bc_mlp", "route", "use", "-", 0), route],
        "sweep": [RunSpec("diffusion", "diffusion_route", "route", "use", "ddim", m)
                  for m in config["sweep_steps"]],
        "ablation": [RunSpec("diffusion", "diffusion_route", "none (goal dropout)", "drop", s, n),
                     RunSpec("diffusion", "diffusion_route", "none (zeroed embedding)", "zero",
                             s, n),
                     RunSpec("diffusion", "diffusion_endpoint", "endpoint", "use", s, n),
                     route],
        "guidance": [route] + [replace(route, guidance=w, costs=mix)
                               for mix in mixes for w in weights],
    }
    chosen = list(plan) if config["experiment"] == "all" else [config["experiment"]]
    return {name: plan[name] for name in chosen}


def guidance_config(config: dict[str, Any], costs: str = "all") -> GuidanceConfig:
    """The cost guidance of the `evaluate.guidance_*` keys at weight w = 1; `costs`
    "no_oracle" drops the route cost (weight 0)."""
    from models.guidance import GuidanceConfig, GuidanceSchedule  # torch: not for the tables

    if costs not in GUIDANCE_MIXES:
        raise ValueError(f"costs must be one of {list(GUIDANCE_MIXES)}, got {costs!r}")
    return GuidanceConfig(
        collision=config["guidance_collision"], offroad=config["guidance_offroad"],
        route=config["guidance_route"] if costs == "all" else 0.0,
        comfort=config["guidance_comfort"],
        half_lane_width_m=config["guidance_half_lane_width_m"],
        offroad_stride=config["guidance_offroad_stride"],
        schedule=GuidanceSchedule(step_size=config["guidance_step_size"],
                                  inner_steps=config["guidance_inner_steps"],
                                  active_fraction=config["guidance_active_fraction"],
                                  max_step_m=config["guidance_max_step_m"]))
