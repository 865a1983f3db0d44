"""`pipelines demo`: synthetic shards -> every stage -> a short summary with the paper's tables.

The embedded default is small enough for a laptop: synthetic scenarios for `training`,
`validation` (an eighth as many, where the study chose the defaults) and `heldout` (as many
again, from another seed: the split the tables are scored on, no setting was chosen on it),
the data stages on a 2-worker LocalCluster, then the demo configuration of the planner
(route and endpoint diffusion models and the BC-MLP baseline, `train.preset = "demo"`) and
every evaluation experiment on `heldout`, and the closed-loop simulation of every planner
on `heldout`. `--scale` multiplies the scenarios and the
training steps.
"""

from __future__ import annotations

import json
from pathlib import Path

from models.config import DEMO_STEPS
from pipelines.artifacts import ArtifactStore, Manifest
from pipelines.config import load_config
from pipelines.evaluation.tables import (experiment_tables, guidance_headline, guidance_tables,
                                         safety_line)
from pipelines.execution import Execution, shared_clients
from pipelines.plots import plot_store_samples
from pipelines.simulation.runs import all_runs, sim_runs
from pipelines.simulation.tables import closed_vs_open, open_loop_min_ade
from pipelines.stages import STAGES
from pipelines.stages import train as train_stage
from pipelines.stages.base import RunContext
from womd_curation.sources import HELDOUT_SPLIT
from womd_curation.synthetic import SyntheticConfig, generate_shards


DEMO_SCENARIOS = 4000
SCORED_SPLIT = HELDOUT_SPLIT


def _make_shards(root: Path, scenarios: int) -> Path:
    other = max(scenarios // 8, 4)
    splits = {"training": (scenarios, 8, 0), "validation": (other, 2, 1),
              HELDOUT_SPLIT: (other, 2, 2)}
    for split, (n, shards, seed) in splits.items():
        if not any((root / split).glob("*.tfrecord*")):
            generate_shards(root / split, SyntheticConfig(num_scenarios=n, num_shards=shards,
                                                          seed=seed))
    return root


def _summary(ctx: RunContext, manifests: dict, figures: list[Path]) -> list[str]:
    lines = []
    c = manifests["curate"].counts
    reasons = ", ".join(f"{r} {n}" for r, n in c["rejected_by_reason"].items()) or "none"
    lines.append(f"curate    {c['records']} records read: {c['kept']} kept, {c['rejected']} "
                 f"rejected ({reasons}), {c['corrupt']} corrupt")
    report = ctx.store.path("curate", manifests["curate"].fingerprint) / "curation.parquet"
    lines.append(f"          report: {report}")
    f = manifests["features"].counts
    per_split = ", ".join(f"{s} {n}" for s, n in f["samples_by_split"].items())
    maneuvers = ", ".join(f"{m} {n}" for m, n in f["maneuvers"].items())
    lines.append(f"features  {f['samples']} samples written ({per_split}); {maneuvers}")
    lines.append(f"          {f['bytes_per_sample']:.0f} bytes/sample, store = "
                 f"{100 * f['store_to_input_ratio']:.2f}% of the input shards")
    s = manifests["stats"].counts
    lines.append(f"stats     isotropic bounds [{s['min_m']:.2f}, {s['max_m']:.2f}] m over "
                 f"{s['n_samples']} training futures")
    p = manifests["pca"].counts
    errors = ", ".join(f"{k.removesuffix('_mean_error_m')} {v:.3f} m" for k, v in p.items()
                       if k.endswith("_mean_error_m"))
    lines.append(f"pca       {p['n_components']} components keep "
                 f"{100 * p['variance_kept']:.5f}% of the variance (unexplained "
                 f"{1 - p['variance_kept']:.1e}; {p['fit_samples']} complete "
                 f"training futures); mean reconstruction error {errors}")
    z = manifests["latents"].counts
    lines.append("latents   " + ", ".join(f"{s} {v['samples']}" for s, v in z.items()))
    pca_dir = ctx.store.path("pca", manifests["pca"].fingerprint)
    lines.append(f"figures   {pca_dir / 'reconstruction.png'}")
    lines.append(f"          {pca_dir / 'latent_anatomy.png'}")
    if figures:
        lines.append(f"          {len(figures)} sample figures in {figures[0].parent}")
    for m in manifests.get("train_all", []):
        t = m.counts
        val = t["best_val_loss"]
        lines.append(f"train     {t['model']}/{t['goal']} ({t['preset']} configuration, "
                     f"{t['parameters']:,} parameters): {t['steps']} steps on "
                     f"{t['train_samples']} samples ({t['excluded_incomplete']} excluded: "
                     f"incomplete future), best validation loss "
                     f"{'-' if val is None else f'{val:.4f}'}; "
                     f"{ctx.store.path('train', m.fingerprint) / 'loss_curve.png'}")
    if "evaluate" in manifests:
        e = manifests["evaluate"]
        root = ctx.store.path("evaluate", e.fingerprint)
        held = " (held out: no setting was chosen on it)" if e.counts["split"] == HELDOUT_SPLIT \
            else ""
        lines.append(f"evaluate  {e.counts['samples']} {e.counts['split']} samples{held}, "
                     f"{e.counts['runs']} runs; per-sample results {root / 'results.parquet'}")
        lines += ["          figures: " + ", ".join(str(root / f) for f in e.counts["figures"])]
        summary = json.loads((root / "summary.json").read_text())  # K = 6 rows: tables.md
        runs, k = summary["runs"], e.config["k"]
        lines.append(safety_line(summary["experiments"], runs, k))
        guided = summary["experiments"].get("guidance")
        if guided:
            lines.append(guidance_headline(guided, runs, k, e.config["guidance_chosen"]))
        lines += ["", experiment_tables(summary["experiments"], runs, [k])]
        if guided:
            lines += ["", guidance_tables(guided, runs, k, e.config["guidance_chosen"],
                                          headline=False)]
    if "simulate" in manifests and "evaluate" in manifests:
        lines += [""] + _simulate_summary(ctx, manifests["simulate"], manifests["evaluate"])
    return lines


def _simulate_summary(ctx: RunContext, sim: Manifest, ev: Manifest) -> list[str]:
    """The closed-loop lines: what ran, the non-reactive table beside open-loop minADE."""
    root = ctx.store.path("simulate", sim.fingerprint)
    c = sim.counts
    summary = json.loads((root / "summary.json").read_text())
    plan = {name: [r for r in all_runs(sim_runs(sim.config)) if r.key in keys]
            for name, keys in summary["experiments"].items()}
    open_loop = open_loop_min_ade(json.loads((ctx.store.path("evaluate", ev.fingerprint)
                                              / "summary.json").read_text()),
                                  ev.config["k"], sim.config["guidance_weight"],
                                  sim.config.get("guidance_costs", "no_oracle"))
    failed = f" ({c['failed']} rollouts not run: see tables.md)" if c["failed"] else ""
    parts = ", ".join(f"{k} {v:.0f} s" for k, v in c["seconds"].items())
    return [f"simulate  {c['samples']} {c['split']} samples closed loop, {c['runs']} runs, "
            f"{c['rollouts']} rollouts{failed}; built in {sim.wall_time_s:.0f} s ({parts}); "
            f"{root / 'tables.md'}",
            "          figures: " + ", ".join(str(root / f) for f in c["figures"]), "",
            closed_vs_open(summary["runs"], plan, open_loop, ev.config["k"])]


def run_demo(out: Path, scenarios: int = DEMO_SCENARIOS, workers: int = 2, scale: float = 1.0,
             steps: int | None = None) -> int:
    """The whole chain; `scale` multiplies the scenarios and the steps (default DEMO_STEPS)."""
    out.mkdir(parents=True, exist_ok=True)
    shards = _make_shards(out / "shards", max(8, round(scenarios * scale)))
    steps = steps or max(1, round(DEMO_STEPS * scale))
    config = load_config(None, ["train.preset=demo", f"train.steps={steps}",
                                f"evaluate.split={SCORED_SPLIT}",
                                f"simulate.split={SCORED_SPLIT}"])
    ctx = RunContext(store=ArtifactStore(out / "artifacts"), config=config,
                     execution=Execution(workers=workers), input=str(shards))
    manifests: dict = {}
    with shared_clients():  # one Dask cluster for the whole chain
        for name, stage in STAGES.items():
            results = (train_stage.run_variants(ctx) if name == train_stage.STAGE
                       else [stage.run(ctx)])
            for manifest, hit in results:
                print(f"{manifest.ref}: "
                      f"{'cache hit' if hit else f'built in {manifest.wall_time_s:.1f} s'}")
            manifests[name] = results[-1][0]
            if name == train_stage.STAGE:
                manifests["train_all"] = [m for m, _ in results]
    figures = plot_store_samples(ctx.store, manifests["features"], out / "figures", n=6)
    print("\nsummary")
    for line in _summary(ctx, manifests, figures):
        print(line)
    from pipelines.report import DEMO_PAGE_LIMIT_BYTES, write_report

    page = write_report(ctx.store, out / "report", manifests["evaluate"].ref)
    size = page.stat().st_size
    print(f"\nreport    {page} ({size / 1e6:.2f} MB; open it in a browser, it needs no server)")
    if size > DEMO_PAGE_LIMIT_BYTES:
        print(f"          warning: above the stated {DEMO_PAGE_LIMIT_BYTES / 1e6:.0f} MB of the "
              f"demo's page")
    return 0
