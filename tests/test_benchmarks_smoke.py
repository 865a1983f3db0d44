"""Every script in benchmarks/ runs: `--help` (exit 0, its docstring, every option described)
and a tiny run of each, whose printed table is checked (its header and rows of numbers), so
that a rename in the packages breaks this suite instead of a user's benchmark.

A script in benchmarks/ without a case in CASES fails test_every_benchmark_has_a_case. The
runs are in this process (as `python benchmarks/NAME.py ARGS` runs: the script's folder
first on sys.path, `__main__`), so the imports are paid once; what a script changes of the
process (environment, torch threads, temporary folder, working directory) is undone after
it. The scripts that need a trained model or a features artifact share one tiny chain
(synthetic shards -> `pipelines run data` -> three 2-step demo models).
"""

from __future__ import annotations

import json
import os
import re
import runpy
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
SCRIPTS = sorted(p.name for p in BENCH.glob("*.py") if not p.name.startswith("_"))

N = r" *-?[\d,.]+(?:e[-+]?\d+)?(?:x|%)? *\|"
"""One numeric cell of a markdown row (1,234.5 | 0.25x | 12.5% | 3e-05), with its bar."""


def row(label: str, cells: int) -> str:
    """A markdown row: the label cell (a regex) and `cells` numeric cells after it."""
    return rf"^\| {label} \|" + N * cells


@dataclass(frozen=True)
class Case:
    """args: the command line ({art}, {features}, {route}, {shards}, {tmp} filled in);
    expect: (regex, least matches) on stdout (multiline); files: paths that must exist
    after; chain: needs the tiny chain."""

    args: tuple[str, ...]
    expect: tuple[tuple[str, int], ...]
    files: tuple[str, ...] = ()
    chain: bool = False


CASES: dict[str, Case] = {          # "SCRIPT" or "SCRIPT (what)": a case of SCRIPT
    "bench_artifact_transfer.py": Case(     # builds its own (one split: fewer files)
        ("--artifacts", "{tmp}/none", "--scenarios", "8", "--items", "1", "--repeat", "1"),
        ((r"^\| transfer \| s \| MB/s \|$", 1), (row(r"push \(fresh prefix\)", 2), 1),
         (row(r"pull \(verified\)", 2), 1), (row(r"s3fs (put|get), recursive[^|]*", 2), 2),
         (row(r"load_split \(training\)", 4), 1), (row(r"SampleDataset items 0\.\.\d+", 4), 1),
         (row(r"numpy batches, 1 epoch", 4), 1))),
    "bench_cli.py": Case(
        ("--records", "synthetic", "--per-shard", "2", "--shards", "2", "--repeats", "1",
         "--skip-scaling", "--no-warm"),
        ((r"^pipelines --help +[\d.]+ ", 1),
         (r"^run (curate|features), 1 shard, --workers 1 +[\d.]+ \( *[\d.]+\)", 2),
         (r"^marginal, --workers 1 \(2 -> 4 records", 1),
         (r"^  curate \+ features kept/s +-?[\d.]+ \(", 1))),
    "bench_guidance.py": Case(
        ("--sizes", "demo", "--scenes", "2", "--k", "2", "--num-steps", "5", "--repeats", "1"),
        ((r"^\| model \| unguided ms/scene \| guided ms/scene \|", 1), (row("demo", 7), 1))),
    "bench_latent.py": Case(
        ("--sizes", "2000", "--chunk", "1000", "--repeats", "1", "--batch", "500"),
        ((row("2,000 | min/max", 8), 1), (row("numpy float64", 2), 1),
         (row(r"torch CPU float(32|64)", 2), 2))),
    "bench_models.py": Case(
        ("--batch", "8", "--store-samples", "64", "--steps", "1", "--warmup", "1",
         "--loader-batches", "1", "--max-workers", "0", "--cold-items", "2", "--k", "2",
         "--num-steps", "2", "--latency-repeats", "1", "--batch-scenes", "2",
         "--batch-repeats", "1", "--eval-scenes", "4", "--train-threads", "1",
         "--eval-threads", "1"),
        ((r"^## 1\. Training: batch 8", 1), (row(r"paper(, dropout=0)?", 9), 2),
         (row("demo preset", 9), 1), (r"^\| plain MLP \(\d+ features, hidden \d+\) \|", 1),
         (row(r"SampleDataset, shuffled DataLoader, 0 workers", 3), 1),
         (row(r"training path \(models\.data\), map (in memory|streamed)", 3), 2),
         (row(r"sample \(latency\)", 7), 1), (row("sample", 7), 1),
         (row(r"evaluate end to end \(predict \+ batching \+ metrics\)", 3), 1),
         (r"^- sampling latency, 1 scene, K = 2, N = 2, 1 thread: [\d.]+ ms", 1))),
    "bench_object_store.py": Case(
        ("--scenarios", "4", "--shards", "2", "--workers", "1", "--repeat", "1"),
        ((r"^read \(framing \+ CRC\), 1 process +[\d.]+ s +\d+ rec/s +[\d.]+ s", 1),
         (r"^curate, 1 core \(in-process tasks\) +[\d.]+ s", 1),
         (r"^building from the bucket: [1-9]\d* object GETs", 1),
         # a cache hit on the bucket reads no object: a real check, not only a number
         (r"^cache hit on the bucket: +0 object GETs, 0 object bytes read", 1))),
    "bench_read_decode.py": Case(
        ("--no-real", "--synthetic", "1", "--synthetic-size", "small", "--mb", "1",
         "--repeats", "1", "--input", "{shards}/heldout", "--max-records", "1"),
        ((r"^(synthetic, small size|heldout/) +fast decode_scenario +[\d.]+ +1 ", 2),
         (r"^synthetic, small size +fast, packed repeated +[\d.]+ .* 0 on reference path$", 1),
         (r"^TFRecord read, CRC on, page cache: [\d.]+ GB/s", 1)), chain=True),
    "bench_sampler_spacing.py": Case(
        ("--artifacts", "{art}", "--samples", "3", "--steps", "2", "--threads", "1"),
        ((r"^\| spacing \| clip z0 \| N \| first t \| minADE \(m\) \| minFDE \(m\) \|", 1),
         (row(r"(trailing|leading) \| (True|False)", 4), 4)), chain=True),
    "bench_scaleout.py": Case(
        ("--scenarios", "4", "--shards", "2", "--size", "small", "--repeat", "1",
         "--workers", "1"),
        ((r"^stage +workers +wall s +parallel s", 1),
         (r"^(curate|features|both) +1 +[\d.]+ +[\d.]+ +-?[\d.]+ +-?[\d.]+% +1\.00x$", 3))),
    "bench_stages.py": Case(
        ("--scenarios-per-shard", "3", "--shards", "2", "--repeats", "1", "--per-core-only"),
        ((r"^6 records; per scenario", 1), (r"^  (tracks|map features|map points) +\d+", 3),
         (r"^curate: read \+ CRC \+ decode \+ filters +\d+$", 1),
         (r"^features: read \+ decode \+ extract \(kept\) +\d+$", 1))),
    "bench_train_ddp.py": Case(     # the 2-rank run only: each run is a new interpreter
        ("--steps", "10", "--batch", "8", "--store-samples", "64", "--rounds", "1",
         "--single-threads"),
        ((r"^\| processes x threads \| samples/s \(median\) \|", 1),
         (r"^\| 2 x 1 \| [\d,]+ \| [\d,]+ \|$", 1))),
    "bench_train_input.py": Case(
        ("--store-samples", "64", "--batch", "8", "--repeats", "1", "--depth", "1"),
        ((r"^paper model: [\d,.]+ MFLOP per training sample", 1),
         (r"^\| input path \| samples/s \(median\) \| runs \| / accelerator need \|", 1),
         (r"^\| current, map (in memory|streamed|spilled to a local file), [^|]+ \| [\d,]+ \| "
          r"[\d,]+ \| [\d.]+x \|", 9))),
    "bench_train_input.py (legacy)": Case(
        ("--store-samples", "64", "--batch", "8", "--repeats", "1", "--path", "legacy"),
        ((r"^\| legacy, map (in memory|streamed) \| [\d,]+ \| [\d,]+ \| [\d.]+x \|", 2),)),
    "bench_transformer.py": Case(
        ("--repeats", "1", "--threads", "1", "--scenes", "2", "--tokens", "10", "--padded", "3"),
        ((r"^\| what \| ms \|", 1),
         (row(r"(nn\.TransformerEncoder|models\.transformer), [^|]+", 1), 5),
         (row(r"(F\.mish|x\*tanh\(softplus\(x\)\)) \(\d+, 512\), 1 thread, per call", 1), 4))),
    "guidance_tradeoff.py": Case(
        ("--features", "{features}", "--model", "{route}/best.pt", "--max-samples", "3",
         "--weights", "0", "4", "--set", "evaluate.k=2", "--set", "evaluate.num_steps=5",
         "--out", "{tmp}/guidance"),
        ((r"^\| w \| minADE \| minFDE \| collision \|", 1), (row("0", 9), 1),
         (row(r"4 \*", 9), 1)),
        files=("{tmp}/guidance/guidance_tradeoff.png", "{tmp}/guidance/fanout_guidance.png"),
        chain=True),
    "guidance_tradeoff.py (no oracle)": Case(
        ("--features", "{features}", "--model", "{route}/best.pt", "--max-samples", "2",
         "--weights", "4", "--set", "evaluate.k=2", "--set", "evaluate.num_steps=5",
         "--costs", "no_oracle"),
        ((r"^## guidance, no oracle input", 1), (row("0", 9), 1), (row(r"4 \*", 9), 1)),
        chain=True),
    "realism.py": Case(
        ("womd19", "{shards}/heldout", "--limit", "3", "--json", "{tmp}/realism.json"),
        ((r"^\| statistic \(moving vehicles unless said\) \| A p50 / p90 \| B p50 / p90 \| "
          r"B / A \|", 1), (r"^\| scenarios \| 19 \| 3 \|", 1),
         (r"^\| (speed now \(m/s\)|8 s displacement \(m\)) \| [\d.]+ / [\d.]+ \| "
          r"[\d.]+ / [\d.]+ \|", 2)),
        files=("{tmp}/realism.json",), chain=True),
    "safety_rates.py": Case(
        ("--features", "{features}", "--models", "{art}/train", "--k", "2", "--num-steps", "2",
         "--samples", "4", "--out", "{tmp}/safety.json"),
        ((r"^\| method \| collision \| best collides \| off-road \|", 1),
         (row("(ground truth|constant velocity)", 10), 2),
         (row(r"(BC-MLP \(route\)|diffusion \((route|endpoint)\)) \[\w+\]", 10), 3),
         (r"^\d+ of \d+ samples have an agent within 10 m", 1)),
        files=("{tmp}/safety.json",), chain=True),
    "bench_simulate.py": Case(
        ("--artifacts", "{art}", "--set", "train.preset=demo", "--set", "train.steps=2",
         "--set", "simulate.k=2", "--set", "simulate.num_steps=2", "--samples", "2",
         "--repeats", "1"),
        ((r"^\| planner \| rollouts/s \| ms/rollout \|", 1),
         (row(r"(log replay|constant velocity|bc mlp|diffusion( guided)? \(cost\))", 6), 5)),
        chain=True),
    "closed_loop_study.py": Case(
        ("--artifacts", "{art}", "--set", "train.preset=demo", "--set", "train.steps=2",
         "--set", "simulate.k=2", "--set", "simulate.num_steps=2", "--set",
         "simulate.max_samples=3", "--split", "heldout", "--safety-stop", "--collisions"),
        ((r"^# diffusion_guided on heldout, \d+ rollouts, stop 3 s / 2 m", 1),
         (r"^\| collision \| offroad \| collision_or_offroad \|", 1),
         (r"^\|" + N * 7 + r" \d+ of \d+ replans \|$", 1)),
        chain=True),
    "study_planner.py": Case(
        ("--artifacts", "{art}", "--steps", "2", "--only", "demo", "--samplers", "N=20",
         "--samples", "3", "--k", "2", "--out", "{tmp}/study.json"),
        ((r"^## models \(K = 20, DDIM N = 100\)$", 1), (row("demo", 11), 2),
         (r"^## sampler levers on demo$", 1), (row("demo: N=20", 11), 1)),
        files=("{tmp}/study.json",), chain=True),
}


def test_every_benchmark_has_a_case():
    """A benchmark added without a smoke case fails here (and a case of a removed one)."""
    assert sorted({name.split()[0] for name in CASES}) == SCRIPTS


# -- --help ---------------------------------------------------------------------------------


def _options_without_help(text: str) -> list[str]:
    """The options of an argparse --help listing that have no description."""
    section = text.split("\noptions:\n", 1)[1]
    entries = re.split(r"\n(?=  -)", section)
    return [e.split()[0] for e in entries
            if e.startswith("  -") and not re.search(r"\S {2,}\S|\n {4,}\S", e.strip("\n"))]


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_describes_what_it_measures_and_its_options(script, tmp_path, monkeypatch,
                                                         capsys):
    with pytest.raises(SystemExit) as done:
        _run(script, ["--help"], tmp_path, monkeypatch)
    text = capsys.readouterr().out
    assert done.value.code in (0, None), f"{script} --help: exit {done.value.code}"
    assert text.startswith("usage: "), text[:500]
    doc = (BENCH / script).read_text().split('"""')[1].strip()
    first = doc.splitlines()[0]
    assert first in text, f"{script} --help does not print its docstring"
    assert not _options_without_help(text), (script, _options_without_help(text))


# -- the tiny runs --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> dict[str, str]:
    """A tiny chain: synthetic training / validation / heldout shards, `pipelines run data`,
    diffusion route and endpoint and BC-MLP route models (demo preset, 2 steps)."""
    from pipelines.cli import main
    from womd_curation.synthetic import SyntheticConfig, generate_shards

    root = tmp_path_factory.mktemp("bench_chain")
    for split, n, seed in (("training", 40, 1), ("validation", 8, 2), ("heldout", 8, 3)):
        generate_shards(root / "in" / split, SyntheticConfig(num_scenarios=n, num_shards=1,
                                                             seed=seed))
    art = root / "art"
    common = ["--artifacts", str(art), "--no-progress"]
    assert main(["run", "data", "--input", str(root / "in"), "--workers", "1", *common]) == 0
    for model, goal in (("diffusion", "route"), ("diffusion", "endpoint"), ("bc_mlp", "route")):
        assert main(["run", "train", *common, "--set", "train.preset=demo", "--set",
                     "train.steps=2", "--set", f"train.model={model}", "--set",
                     f"train.goal={goal}"]) == 0
    (features,) = [p for p in (art / "features").iterdir() if not p.name.startswith(".")]
    return {"art": str(art), "features": str(features), "shards": str(root / "in"),
            "route": _train(art, "diffusion", "route")}


def _train(art: Path, model: str, goal: str) -> str:
    for p in (art / "train").iterdir():
        if (p / "manifest.json").is_file():
            m = json.loads((p / "manifest.json").read_text())["config"]["model"]
            if (m["model"], m["goal"]) == (model, goal):
                return str(p)
    raise AssertionError(f"no {model}/{goal} train artifact in {art}")


def _run(script: str, args: list[str], tmp: Path, monkeypatch) -> None:
    """`python benchmarks/SCRIPT ARGS` in this process, from `tmp`; what it changes of the
    process is undone."""
    import s3fs
    import torch

    path = BENCH / script
    threads = torch.get_num_threads()
    monkeypatch.chdir(tmp)
    monkeypatch.setattr(sys, "argv", [str(path), *args])
    monkeypatch.setattr(sys, "path", [str(BENCH)] + [      # as `python SCRIPT`: not the repo
        p for p in sys.path if Path(p or ".").resolve() not in (REPO, REPO / "tests")])
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    try:
        with mock.patch.dict(os.environ, {"TMPDIR": str(tmp)}):
            runpy.run_path(str(path), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
        s3fs.S3FileSystem.clear_instance_cache()


@pytest.mark.parametrize("name", sorted(CASES))
def test_tiny_run_prints_its_table(name, request, tmp_path, monkeypatch, capsys):
    case, script = CASES[name], name.split()[0]
    paths = {"tmp": str(tmp_path)}
    if case.chain:
        paths |= request.getfixturevalue("chain")
    try:
        _run(script, [a.format(**paths) for a in case.args], tmp_path, monkeypatch)
    except SystemExit as e:
        assert e.code in (0, None), f"{script} exited with {e.code}"
    out = capsys.readouterr().out
    for pattern, least in case.expect:
        found = len(re.findall(pattern, out, re.M))
        assert found >= least, f"{script}: {found} lines match {pattern!r} " \
                               f"(want >= {least}):\n{out[-4000:]}"
    for f in case.files:
        assert Path(f.format(**paths)).is_file(), f
