"""TFRecord read throughput (CRC on) and Scenario decode latency.

    python benchmarks/bench_read_decode.py [--mb 512] [--repeats 15] [--synthetic 20]
                                           [--synthetic-size real] [--input DIR] [--no-real]

Prints a table of medians. Reading is measured from the page cache (the shard is read once
before timing). Decode is measured per record on one core: the fast path, the reference path
(attribute access on the parsed message), and protobuf's parse alone for scale, on the real
WOMD sample (shared/womd_samples, when present), on the records of the shards in `--input`
and on synthetic WOMD-sized records. Each record is also re-encoded as other writers lay it
out (fields in descending order, defaults dropped, unknown fields, repeated scalars packed;
tests/_reencode.py) and the fast path timed on it alternately with the record as written, with
the median ratio of the two.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import sys

from womd_curation.decode import DecodeTally, decode_scenario, scenario_from_proto
from womd_curation.proto import scenario_pb2 as pb
from womd_curation.tfrecord import read_records, write_records

REAL = Path(__file__).resolve().parents[2] / "shared" / "womd_samples" / \
    "motion_data_one_scenario.tfrecord"
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _reencode import reencode  # noqa: E402  (the tests' re-encoder, shared)

from _cli import parser  # noqa: E402

ENCODINGS = {"reversed field order": dict(reverse=True),
             "defaults dropped": dict(drop_defaults=True),
             "unknown fields": dict(unknown=True),
             "packed repeated": dict(packed=True)}


def _median_ms(fn, data: bytes, repeats: int) -> float:
    fn(data)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(data)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def _paired_median_ms(fn, a: bytes, b: bytes, repeats: int) -> tuple[float, float]:
    """Median ms of fn(a) and of fn(b), timed alternately: the ratio of the two is then not
    moved by the machine's drift between two blocks of runs (which moved it 0.9-2.1x here)."""
    fn(a), fn(b)
    ta, tb = [], []
    for _ in range(repeats):
        for data, times in ((a, ta), (b, tb)):
            t = time.perf_counter()
            fn(data)
            times.append(time.perf_counter() - t)
    return statistics.median(ta) * 1e3, statistics.median(tb) * 1e3


def bench_read(records: list[bytes], mb: int, repeats: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.tfrecord"
        total = 0
        out = []
        while total < mb * 2**20:
            for r in records:
                out.append(r)
                total += len(r)
        write_records(path, out)
        size = path.stat().st_size
        for _ in read_records(path):  # warm the page cache
            pass
        rates = []
        for _ in range(repeats):
            t = time.perf_counter()
            n = sum(len(r.data) for r in read_records(path))
            rates.append(size / (time.perf_counter() - t) / 1e9)
        assert n > 0
    return statistics.median(rates), size / 1e6


def decode_rows(name: str, records: list[bytes], repeats: int) -> list[tuple]:
    rows = []
    for label, fn in (("fast decode_scenario", decode_scenario),
                      ("reference (attribute access)",
                       lambda d: scenario_from_proto(pb.Scenario.FromString(d))),
                      ("protobuf parse only", pb.Scenario.FromString)):
        per_record = [_median_ms(fn, d, repeats) for d in records]
        rows.append((name, label, statistics.median(per_record), len(records),
                     statistics.median(len(d) for d in records) / 1e6))
    for label, options in ENCODINGS.items():
        variant = [reencode(d, pb.Scenario.DESCRIPTOR, **options) for d in records]
        tally = DecodeTally()
        for d in variant:
            decode_scenario(d, tally=tally)
        pairs = [_paired_median_ms(decode_scenario, d, v, repeats)
                 for d, v in zip(records, variant)]
        ratio = statistics.median(v / d for d, v in pairs)
        rows.append((name, f"fast, {label}", statistics.median(v for _, v in pairs),
                     len(records), statistics.median(len(d) for d in variant) / 1e6,
                     f"{ratio:.2f}x canonical (timed alternately with it), "
                     f"{tally.reference} on reference path"))
    return rows


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--mb", type=int, default=512, help="size of the shard read back")
    ap.add_argument("--repeats", type=int, default=15, help="timed runs per record (median)")
    ap.add_argument("--synthetic", type=int, default=20, help="synthetic records")
    ap.add_argument("--synthetic-size", choices=("real", "small"), default="real",
                    help="their size (real: WOMD-sized)")
    ap.add_argument("--no-real", action="store_true",
                    help="leave out the real WOMD sample (measured by default where present)")
    ap.add_argument("--input", type=Path, help="a folder of real shards to measure too")
    ap.add_argument("--max-records", type=int, default=50, help="records read from --input")
    args = ap.parse_args()
    sources: list[tuple[str, list[bytes]]] = []
    if REAL.is_file() and not args.no_real:
        sources.append(("real WOMD sample", [r.data for r in read_records(REAL)]))
    if args.input:
        from womd_curation.sources import find_shards

        found: list[bytes] = []
        for shard in find_shards(str(args.input)):
            found += [r.data for r in read_records(shard)][:args.max_records - len(found)]
            if len(found) >= args.max_records:
                break
        sources.append((f"{args.input.name}/", found))
    try:
        from womd_curation.synthetic import SyntheticConfig, make_scenario

        cfg = SyntheticConfig(num_scenarios=args.synthetic, num_shards=1, seed=0,
                              size=args.synthetic_size)
        sources.append((f"synthetic, {args.synthetic_size} size", [
            make_scenario(cfg, i).SerializeToString(deterministic=True)
            for i in range(args.synthetic)]))
    except ImportError:
        pass
    print(f"{'records':<22} {'decoder':<34} {'median ms':>10} {'n':>4} {'MB/rec':>7}")
    for name, records in sources:
        for row in decode_rows(name, records, args.repeats):
            note = f"  {row[5]}" if len(row) > 5 else ""
            print(f"{row[0]:<22} {row[1]:<34} {row[2]:>10.2f} {row[3]:>4} {row[4]:>7.2f}{note}")
    rate, size = bench_read(sources[-1][1], args.mb, max(3, args.repeats // 3))
    print(f"\nTFRecord read, CRC on, page cache: {rate:.2f} GB/s (median, {size:.0f} MB shard)")


if __name__ == "__main__":
    main()
