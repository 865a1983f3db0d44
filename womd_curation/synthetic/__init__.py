"""Synthetic WOMD scenarios: TFRecord shards of `Scenario` protos, deterministic for a seed.

Scenario `index` of a dataset depends only on (seed, index) (`numpy.random.default_rng([seed,
index])`), so shards can be written in any order or in parallel and come out byte-identical;
and on no CPU feature: every value written is computed with `.fmath` (sin, cos, arctan2, exp,
log, hypot from IEEE-754 basic operations) rather than numpy's CPU-dispatched ufuncs, `**` or
BLAS products, so a seed gives the same bytes on any machine with the same numpy and protobuf
(`tests/test_portable_bytes.py` regenerates shards with numpy's SIMD targets, glibc's FMA
builds and OpenBLAS's kernel switched off and compares bytes).

What a scenario holds (layouts: `.map`; the SDC's maneuver: `.sdc`; other agents and
tracks: `.agents`, on the lanes: `.traffic`; signals: `.signals`; the traffic simulation:
`.sim`; where in its lane a driver drives: `.lateral`; tracking noise: `.noise`). How it moves
is calibrated against real WOMD with `womd_curation.realism` (`benchmarks/realism.py`):

- 91 timestamps at 10 Hz with WOMD-like jitter, current_time_index 10, a 16-hex scenario_id;
- a road layout (straight road, curve, 3-way or 4-way junction; 1-3 lanes each way) with lane
  centerlines ~0.5 m apart and their entry/exit lanes, road lines, curbs, crosswalks, stop
  signs, speed bumps, driveways, placed at a random rotation and a world offset of thousands
  of metres, on a sloped ground;
- traffic lights: 91 dynamic map states whose lane states (junction lanes, stop point at the
  stop line) cycle GO -> CAUTION -> STOP;
- the SDC (track `sdc_track_index`, not always the last) driving one maneuver of
  `MANEUVERS`; at junctions the same approach leads straight, left or right, so the goal
  matters; a share never moves and a share has validity gaps (1-4 and >4 steps, sometimes
  over the current step);
- other vehicles on lanes (platoons at 0.6-1x the limit, mostly straight on at junctions,
  queues at red lights that leave on green, lane changes, cars pulling out of and into the
  parking strips), parked cars at the curb, pedestrians on sidewalks and crosswalks, cyclists,
  a few other objects; tracks appear and disappear; invalid states carry only center_z = -1
  and valid = false; some headings lie outside [-pi, pi) as in WOMD;
- drivers off the lane centreline (a bias, a slow wander, corners cut or taken wide; the SDC
  closer to it) and tracking noise on every written state (AR(1), mostly along the direction
  of travel, a level per track; the SDC's localisation a tenth of it);
- tracks_to_predict (1-8, mostly moving vehicles seen over the whole future, sometimes the
  SDC) and objects_of_interest.

`generate_shards` also writes `_synthetic_truth.parquet` (one row per scenario, the columns of
`ScenarioTruth`): the ground truth later stages test against.

The records are built directly in protobuf wire format with numpy (`.wire`, `.scene`)
(points and track states in bulk) and parsed once; `SerializeToString(deterministic=True)`
of the result is what the shards hold.
"""

from womd_curation.synthetic.config import (PRESETS, TRUTH_FILE, ScenarioTruth, SyntheticConfig,
                                            shard_name, shard_ranges)
from womd_curation.synthetic.map import LAYOUTS
from womd_curation.synthetic.scene import generate_scenario
from womd_curation.synthetic.sdc import MANEUVERS
from womd_curation.synthetic.writer import (generate_shard, generate_shards, make_scenario,
                                            read_truth, write_truth)

__all__ = ["LAYOUTS", "MANEUVERS", "PRESETS", "TRUTH_FILE", "ScenarioTruth", "SyntheticConfig",
           "generate_scenario", "generate_shard", "generate_shards", "make_scenario", "read_truth",
           "shard_name", "shard_ranges", "write_truth"]
