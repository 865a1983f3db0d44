"""The synthetic dataset's settings (`SyntheticConfig`, size presets), the truth row
of one scenario, and how scenarios are named and split into shards."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from womd_curation.synthetic.map import LAYOUTS

TRUTH_FILE = "_synthetic_truth.parquet"


@dataclass(frozen=True)
class Preset:
    """Scene size: track count range, target record size range (bytes; None: the track count
    is drawn log-uniformly in its range instead of filling the record to a size), traffic
    spacing (m), points per lane segment, least number of map features."""

    tracks: tuple[int, int]
    record_bytes: tuple[int, int] | None
    spacing: float
    segment_points: tuple[int, int]
    min_features: int


PRESETS = {
    "small": Preset((20, 40), (60_000, 140_000), 25.0, (30, 100), 40),
    # WOMD-size: tracks drawn log-uniformly in 37..257 (record_bytes None), maps of 10k-40k
    # points in 200-650 features (map.REAL_ROAD_M / REAL_ARM_M).
    "real": Preset((37, 257), None, 14.0, (20, 76), 210),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """A synthetic dataset.

    Attributes:
        num_scenarios: records in all.
        num_shards: files; scenarios are split contiguously across them.
        seed: dataset seed; scenario i depends only on (seed, i).
        size: "small" (fast test scenes: ~20 tracks, roads of 180-240 m, junction arms of
            60-85 m, ~0.15-0.35 MB records) or "real" (WOMD-sized: 37-257 tracks, 200-650 map
            features with 10k-40k points, ~0.6-2.4 MB records).
        static_share: share of scenarios whose SDC never moves (< 1 m over the track).
        gap_share: share of scenarios with validity gaps injected into the SDC track.
        layout_weights: relative weights of LAYOUTS (straight, curve, junction3, junction4).
        prefix: shard file name prefix (`<prefix>.tfrecord-00000-of-00004`).
        compress: GZIP shards (as TFRecordOptions(compression_type="GZIP")).
    """

    num_scenarios: int = 64
    num_shards: int = 4
    seed: int = 0
    size: str = "small"
    static_share: float = 0.1
    gap_share: float = 0.1
    layout_weights: tuple[float, float, float, float] = (0.2, 0.15, 0.25, 0.4)
    prefix: str = "synthetic"
    compress: bool = False

    def __post_init__(self) -> None:
        if self.num_scenarios < 0:
            raise ValueError(f"num_scenarios must be >= 0, not {self.num_scenarios}")
        if self.num_shards < 1:
            raise ValueError(f"num_shards must be >= 1, not {self.num_shards}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, not {self.seed}")
        if self.size not in PRESETS:
            raise ValueError(f"size must be one of {sorted(PRESETS)}, not {self.size!r}")
        for name in ("static_share", "gap_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be within [0, 1], not {getattr(self, name)}")
        w = self.layout_weights
        if len(w) != len(LAYOUTS) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"layout_weights must be {len(LAYOUTS)} non-negative weights, not {w}")
        if not self.prefix or "/" in self.prefix or "tfrecord" in self.prefix:
            raise ValueError(f"bad shard prefix {self.prefix!r}")


@dataclass(frozen=True)
class ScenarioTruth:
    """Ground truth of one synthetic scenario (a row of the truth file).

    Attributes:
        scenario_index, scenario_id: position in the dataset; the record's scenario_id.
        shard, shard_index, record_index: the shard file name, its number, the record's index
            in it ("" / -1 / -1 for an index outside config.num_scenarios).
        layout: one of LAYOUTS; control: "signal" | "all_stop" | "minor_stop" | "none";
        lanes_per_direction: "n_out+n_in" of the main road.
        sdc_track_index: as in the record. sdc_maneuver: one of MANEUVERS.
        sdc_route: the SDC's way through a junction ("straight" / "left" / "right"; "none" on
            a single road or when parked).
        is_static: the SDC never moves (< 1 m over the track); static_kind: "parked" (at the
            curb) or "queue" (standing in a lane), "" otherwise.
        sdc_max_gap: longest run of invalid SDC states between its first and last valid one
            (what a validity-gap filter measures; 0: none); sdc_num_gaps: gaps injected;
            sdc_valid_at_current: the SDC's state at current_time_index is valid.
        queue_ahead: vehicles standing ahead of the SDC in its lane (waiting / stopping behind).
        lane_change_to: "left" / "right" for lane changes, else "".
        has_traffic_lights: the record carries signal lane states of a signalised junction.
        num_tracks, num_map_features: counts in the record.
        sdc_speed_at_current (m/s, NaN when that state is invalid), sdc_displacement_m (first
            to last valid position).
        record_bytes: serialised size (set by generate_shard; 0 from generate_scenario).
    """

    scenario_index: int
    scenario_id: str
    shard: str
    shard_index: int
    record_index: int
    layout: str
    control: str
    lanes_per_direction: str
    sdc_track_index: int
    sdc_maneuver: str
    sdc_route: str
    is_static: bool
    static_kind: str
    sdc_max_gap: int
    sdc_num_gaps: int
    sdc_valid_at_current: bool
    queue_ahead: int
    lane_change_to: str
    has_traffic_lights: bool
    num_tracks: int
    num_map_features: int
    sdc_speed_at_current: float
    sdc_displacement_m: float
    record_bytes: int = 0


# ---------------------------------------------------------------- naming and splitting


def shard_name(config: SyntheticConfig, shard: int) -> str:
    suffix = ".gz" if config.compress else ""
    return f"{config.prefix}.tfrecord-{shard:05d}-of-{config.num_shards:05d}{suffix}"


def shard_ranges(config: SyntheticConfig) -> list[range]:
    """Scenario indices of each shard: contiguous, sizes differ by at most one."""
    n, s = config.num_scenarios, config.num_shards
    return [range(k * n // s, (k + 1) * n // s) for k in range(s)]


def locate(config: SyntheticConfig, index: int) -> tuple[int, int]:
    for k, r in enumerate(shard_ranges(config)):
        if index in r:
            return k, index - r.start
    return -1, -1


def scenario_id(seed: int, index: int) -> str:
    return hashlib.blake2b(f"efficient-virtuoso/synthetic/{seed}/{index}".encode(),
                           digest_size=8).hexdigest()


# ---------------------------------------------------------------- wire format

