"""How two sets of scenarios move, side by side: the table of REAL_WOMD_STATS.md for any two
shard sets (real vs synthetic, or two generator versions), with the ratio B / A and a check
against the 0.67x-1.5x target of issue 30.

    python benchmarks/realism.py SHARDS_A SHARDS_B [--labels A,B] [--limit N] [--json FILE]

SHARDS_A / SHARDS_B: a shard file, a folder of shards (searched recursively), a quoted glob,
or several of these joined by commas. SHARDS_A may also be `womd19`: the 19-scenario real
table of REAL_WOMD_STATS.md (its p50 / p90 values, not shards). The definitions are those of
the stats file (see `womd_curation.realism`): complete vehicles (valid now and over the 8 s
future), moving (>= 5 m in 8 s), CV ADE / FDE from the logged velocity now, |heading change|,
max |dv| over 1 s, tracking jitter and max |jerk| from a centred cubic Savitzky-Golay fit over
11 steps on the future, and the egos' (SDC + moving tracks_to_predict) distance to the
nearest non-bike lane centreline. Rows marked "(target)" are the issue's targets.

Example (the demo's held-out synthetic shards against the five real samples):

    python benchmarks/realism.py ../shared/womd_samples demo_out/shards/heldout \\
        --labels real,synthetic
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from womd_curation.errors import WomdError
from womd_curation.realism import WOMD19, markdown, compare, resolve, shard_stats, summary


def _side(spec: str, limit: int | None) -> tuple[dict, int, float]:
    if spec == "womd19":
        return dict(WOMD19), 0, 0.0
    shards = resolve(spec)
    t0 = time.perf_counter()
    s = summary(shard_stats(shards, limit))
    return s, len(shards), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("shards_a", metavar="SHARDS_A", help="shards (or womd19)")
    ap.add_argument("shards_b", metavar="SHARDS_B", help="shards")
    ap.add_argument("--labels", default="A,B", help="column names, comma separated (A,B)")
    ap.add_argument("--limit", type=int, default=None, help="read at most N scenarios per side")
    ap.add_argument("--json", dest="json_out", help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    labels = tuple(args.labels.split(","))
    if len(labels) != 2 or not all(labels):
        print(f"realism: --labels must be two names joined by a comma, not {args.labels!r}",
              file=sys.stderr)
        return 2
    if args.limit is not None and args.limit < 1:
        print(f"realism: --limit must be >= 1, not {args.limit}", file=sys.stderr)
        return 2
    try:
        a, na, ta = _side(args.shards_a, args.limit)
        b, nb, tb = _side(args.shards_b, args.limit)
    except (WomdError, OSError) as e:
        print(f"realism: {e}", file=sys.stderr)
        return 1
    print(markdown(a, b, labels))
    for lab, spec, n, t, s in ((labels[0], args.shards_a, na, ta, a), (labels[1], args.shards_b, nb, tb, b)):
        if n:
            print(f"\n{lab}: {spec}: {n} shard(s), {s['scenarios']} scenarios read in {t:.1f} s")
    if args.json_out:
        rows = compare(a, b)
        with open(args.json_out, "w") as f:
            json.dump({"labels": labels, "a": a, "b": b, "rows": rows}, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
