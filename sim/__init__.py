"""Closed-loop simulation of a planner on WOMD scenarios (numpy, float64, scene frame, 10 Hz).

- :mod:`sim.dynamics`: the ego's kinematic bicycle model (waymax's invertible model, its
  limits), its exact inverse and waymax's kinematic infeasibility;
- :mod:`sim.tracker`: pure pursuit + a PD speed controller that turns a plan into actions;
- :mod:`sim.agents`: reactive agents (IDM along their logged paths);
- :mod:`sim.metrics`: per-rollout closed-loop metrics (waymax- and nuPlan-style);
- :mod:`sim.world`: a decoded scenario to drive, and the planner input built from the
  simulated state by the store's own feature code;
- :mod:`sim.planners`: the planners the simulator drives;
- :mod:`sim.rollout`: the closed loop (replan, track, step, agents).

Uses ``features`` and ``models``, never ``pipelines``.
"""
