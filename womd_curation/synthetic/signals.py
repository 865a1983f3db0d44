"""Traffic signals of the synthetic generator: the WOMD lane-state codes and a two-group
fixed-time cycle planned around what the SDC's maneuver needs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# TrafficSignalLaneState.State codes
UNKNOWN, ARROW_STOP, ARROW_CAUTION, ARROW_GO, STOP, CAUTION, GO = 0, 1, 2, 3, 4, 5, 6


@dataclass(frozen=True)
class SignalPlan:
    """A two-group fixed-time cycle: group `g` is green from `anchor` for `green[g]` s, then
    3 s yellow and an all-red, then the other group; periodic."""

    anchor: float
    green: tuple[float, float]
    yellow: float
    all_red: float
    sdc_group: int

    def states(self, times: np.ndarray) -> np.ndarray:
        """(2, len(times)) true states (GO / CAUTION / STOP) of groups 0 and 1."""
        g = self.sdc_group
        o = 1 - g
        y, r = self.yellow, self.all_red
        cycle = self.green[0] + self.green[1] + 2 * (y + r)
        out = np.empty((2, len(times)), dtype=np.int64)
        for grp, start in ((g, self.anchor), (o, self.anchor + self.green[g] + y + r)):
            tau = np.mod(times - start, cycle)
            gr = self.green[grp]
            out[grp] = np.where(tau < gr, GO, np.where(tau < gr + y, CAUTION, STOP))
        return out


def signal_plan(rng: np.random.Generator, sdc_group: int, need: str, t: float = 0.0) -> SignalPlan:
    """A cycle meeting the SDC's need on its group.

    need: "go_until" (green over [0, t]), "yellow_at" (green ends at t, then red past 9.1 s),
        "red_until" (red over [0, t), green from t), "red_all" (red over the whole 9.1 s),
        "any" (random phase).
    """
    y, r = 3.0, float(rng.uniform(1.0, 2.0))
    g_sdc, g_other = float(rng.uniform(8.0, 24.0)), float(rng.uniform(7.0, 22.0))
    if need == "go_until":
        g_sdc = max(g_sdc, t + 0.5)
        anchor = -float(rng.uniform(0.0, g_sdc - t))
    elif need == "yellow_at":
        anchor = t - g_sdc
        g_other = max(g_other, 9.3 - t - 2 * (y + r))
    elif need == "red_until":
        anchor = t
    elif need == "red_all":
        g_other = max(g_other, 12.0)  # green starts after 9.1 s, the previous one ended before 0
        anchor = float(rng.uniform(9.3, g_other + y + 2 * r))
    else:
        anchor = -float(rng.uniform(0.0, g_sdc + g_other + 2 * (y + r)))
    green = (g_sdc, g_other) if sdc_group == 0 else (g_other, g_sdc)
    return SignalPlan(anchor, green, y, r, sdc_group)
