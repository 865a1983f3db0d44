"""The `pipelines` command line: run stages, inspect and verify artifacts, make synthetic data."""

# Imports: only light modules at the top (the parser, errors, the artifact store, the stage
# names: `pipelines.stages.STAGES` imports a stage when it is looked up); a command imports
# what only it needs inside its function, so that `pipelines --help` and the data stages never
# import torch, and Dask is imported only where a cluster starts (tests/test_cli_imports.py).

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
from pathlib import Path

from pipelines.artifacts import ArtifactError, ArtifactStore
from pipelines.config import ConfigError, load_config
from pipelines.execution import Execution, preload_task_modules, shared_clients
from pipelines.stages import STAGES
from pipelines.stages.base import RunContext, StageError
from womd_curation import storage
from womd_curation.errors import WomdError

log = logging.getLogger("pipelines")
DATA_STAGES = ["curate", "features", "stats", "pca", "latents"]


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", help="a shard, a folder of shards (or of split folders), or a "
                   "glob; or an fsspec URL of the same (s3://, gs://, ...)")
    p.add_argument("--split", help="split name for a folder of shards (default: the folder name)")
    p.add_argument("--config", help="a TOML file overriding pipeline.toml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override one config value (repeatable)")
    p.add_argument("--artifacts", help="artifact store root, a POSIX path (default: "
                   "run.artifacts_root)")
    p.add_argument("--workers", type=_non_negative,
                   help="Dask LocalCluster workers (default: run.workers; 0 = cores)")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--on-error", choices=("fail", "skip"), help="corrupt input records: stop, or record and go on")
    p.add_argument("--from", dest="upstream", action="append", default=[], metavar="STAGE@FINGERPRINT",
                   help="consume this artifact instead of the newest of its stage (repeatable)")
    p.add_argument("--force", action="store_true", help="recompute even when the artifact exists")
    p.add_argument("--no-progress", action="store_true", help="log lines instead of a progress bar")


class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors as one line and exit code 2 (like config errors)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 = one per core), got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pipelines", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run a stage, `data` (curate .. latents) or `all`")
    run.add_argument("stage", choices=[*STAGES, "data", "all"])
    _add_run_options(run)
    demo = sub.add_parser("demo", help="synthetic shards -> every stage, with a summary")
    demo.add_argument("--out", default="demo_out", help="folder for shards, artifacts and figures")
    demo.add_argument("--scenarios", type=int, default=None,
                      help="training scenarios (default: pipelines.demo.DEMO_SCENARIOS); "
                           "validation and heldout: an eighth each")
    demo.add_argument("--scale", type=float, default=1.0,
                      help="multiply the scenarios and the training steps (e.g. 4 for a longer run)")
    demo.add_argument("--steps", type=int, default=None,
                      help="training steps per model (default: 3000 x scale)")
    demo.add_argument("--workers", type=_non_negative, default=2)
    synth = sub.add_parser("synth", help="write synthetic WOMD-format shards")
    synth.add_argument("--out", required=True)
    synth.add_argument("--scenarios", type=int, default=64)
    synth.add_argument("--shards", type=int, default=4)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--size", choices=("small", "real"), default="small",
                       help="small: fast test scenes; real: WOMD-sized scenes (~1 MB records)")
    plot = sub.add_parser("plot", help="figures of a committed artifact")
    plot.add_argument("what", choices=("samples",))
    plot.add_argument("--n", type=int, default=6)
    plot.add_argument("--out", required=True)
    plot.add_argument("--split", default=None)
    plot.add_argument("--from", dest="ref", default="features", help="features[@FINGERPRINT]")
    plot.add_argument("--artifacts", default=None)
    plot.add_argument("--config", default=None)
    export = sub.add_parser("export-predictions",
                            help="an evaluate artifact's samples as the official WOMD "
                                 "MotionChallengeSubmission (binary protobuf)")
    export.add_argument("--out", required=True, help="the .binproto file to write")
    export.add_argument("--from", dest="ref", default="evaluate", help="evaluate[@FINGERPRINT]")
    export.add_argument("--model", default="diffusion_route",
                        choices=("diffusion_route", "diffusion_endpoint", "bc_mlp",
                                 "constant_velocity"), help="which evaluated model's samples")
    export.add_argument("--split", default=None,
                        help="default: the split evaluate scored (another split of the same "
                             "sample store, e.g. testing, is sampled the same way, unchecked)")
    export.add_argument("--scores", choices=("density", "uniform"), default="density",
                        help="trajectory confidences: endpoint density among the K samples, "
                             "or 1/6 each")
    export.add_argument("--account-name", default="")
    export.add_argument("--method-name", default="efficient-virtuoso",
                        help="unique_method_name")
    export.add_argument("--author", dest="authors", action="append", default=[])
    export.add_argument("--affiliation", default="")
    export.add_argument("--description", default="")
    export.add_argument("--method-link", default="")
    export.add_argument("--artifacts", default=None)
    export.add_argument("--config", default=None)
    report = sub.add_parser("report", help="one self-contained HTML page of a chain")
    report.add_argument("ref", nargs="?", default=None,
                        help="STAGE or STAGE@FINGERPRINT: the chain behind it (default: the "
                             "newest chain)")
    report.add_argument("--out", default="report", help="folder for index.html")
    report.add_argument("--artifacts", default=None)
    report.add_argument("--config", default=None)
    for name, text in (("ls", "list artifacts"), ("show", "show a manifest and its lineage"),
                       ("verify", "check artifact files against their manifests")):
        p = sub.add_parser(name, help=text)
        if name != "ls":
            p.add_argument("ref", nargs="?" if name == "verify" else None,
                           help="STAGE or STAGE@FINGERPRINT")
        if name != "show":
            p.add_argument("--store", default=None,
                           help=f"{name} a remote store (an fsspec URL or a folder) instead; "
                                f"verify reads every object back")
        p.add_argument("--artifacts", default=None)
        p.add_argument("--config", default=None)
    _add_transfer_parsers(sub)
    return parser


def _add_transfer_parsers(sub) -> None:
    """push / pull / select (pipelines.artifacts.transfer, pipelines.selection)."""
    push = sub.add_parser("push", help="copy artifacts (default: the newest chain) and their "
                          "lineage's manifests to an fsspec URL or a folder")
    push.add_argument("dest", help="s3://bucket/prefix, gs://..., any fsspec URL, or a folder")
    push.add_argument("refs", nargs="*", metavar="STAGE@FINGERPRINT")
    push.add_argument("--force", action="store_true",
                      help="replace an artifact the destination holds with other bytes")
    pull = sub.add_parser("pull", help="bring an artifact from an fsspec URL or a folder "
                          "into the local store, verified")
    pull.add_argument("src")
    pull.add_argument("ref", metavar="STAGE[@FINGERPRINT]")
    pull.add_argument("--with-upstream", action="store_true",
                      help="and every ancestor the source holds")
    pull.add_argument("--force", action="store_true",
                      help="replace a local artifact that has other bytes")
    select = sub.add_parser("select", help="a selection of a features artifact's samples "
                            "from a polars SQL expression")
    select.add_argument("--from", dest="ref", default="features", help="features[@FINGERPRINT]")
    select.add_argument("--where", required=True,
                        help="polars SQL expression, e.g. \"maneuver IN ('left', 'right')\"")
    select.add_argument("--table", default="index", choices=("index", "curation", "results"),
                        help="what the expression filters: index.parquet (default), the "
                             "curate artifact's curation.parquet or an evaluate artifact's "
                             "results.parquet")
    select.add_argument("--evaluate", default=None, help="evaluate@FINGERPRINT for "
                        "--table results (default: the newest on these features)")
    for p in (push, pull, select):
        p.add_argument("--artifacts", default=None)
        p.add_argument("--config", default=None)


def _store(args: argparse.Namespace, config: dict) -> ArtifactStore:
    root = args.artifacts or config["run"]["artifacts_root"]
    if storage.is_url(root):
        raise StageError(f"artifact store {storage.redact(root)}: must be a POSIX filesystem "
                         f"path (local or shared), not object storage: an artifact is "
                         f"committed by an atomic rename, which object stores do not have")
    return ArtifactStore(Path(storage.local_path(root)))


def _context(args: argparse.Namespace) -> RunContext:
    config = load_config(args.config, args.overrides)
    run_cfg = config["run"]
    upstream = {}
    for ref in args.upstream:
        stage, _, fp = ref.partition("@")
        if stage not in STAGES or not fp:
            raise ConfigError(f"--from {ref}: expected STAGE@FINGERPRINT with STAGE one of {list(STAGES)}")
        upstream[stage] = ref
    workers = args.workers if args.workers is not None else run_cfg["workers"]
    return RunContext(
        store=_store(args, config), config=config,
        execution=Execution(workers=workers, scheduler=args.scheduler,
                            progress=False if args.no_progress else None),
        input=args.input, split=args.split, upstream=upstream, force=args.force,
        on_error=args.on_error or run_cfg["on_error"])


def cmd_run(args: argparse.Namespace) -> int:
    ctx = _context(args)
    stages = {"all": list(STAGES), "data": DATA_STAGES}.get(args.stage, [args.stage])
    for name in stages:  # every bad value is reported before any stage runs
        check = getattr(STAGES[name], "check_config", None)
        if check is not None:
            check(ctx.section(name))
    gate = None
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # torchrun: only train uses every rank
        from pipelines.ranks import RankGate

        gate = RankGate.join(ctx.section("train"))
    preload_task_modules([module for name in stages for module in getattr(
        STAGES[name], "WORKER_MODULES", (f"pipelines.stages.{name}",))])
    # one Dask cluster for the whole chain; torchrun's process group left before exit
    with shared_clients(), gate or contextlib.nullcontext():
        for name in stages:
            def work(name: str = name) -> list:
                if name == "train" and args.stage == "all":  # every model evaluate needs
                    return STAGES[name].run_variants(ctx)
                return [STAGES[name].run(ctx)]

            ran = True
            if gate is None or name == "train":
                results = work()
            else:
                results, ran = gate.run_in_rank0(name, work, ctx.store)
            for manifest, hit in results:
                verdict = "cache hit, skipped" if hit else f"built in {manifest.wall_time_s:.1f} s"
                by = "" if ran else f" by rank 0 (rank {gate.place.rank} waited)"
                print(f"{manifest.ref}: {verdict}{by}; "
                      f"{json.dumps(manifest.counts, sort_keys=True)}")
    return 0


def cmd_ls(args: argparse.Namespace) -> int:
    if args.store:
        from pipelines.artifacts.remote import RemoteStore

        remote = RemoteStore(args.store)
        manifests, where = remote.list_all(), storage.redact(args.store)
        lineage = remote.lineage_only()
        if lineage:
            print(f"{where}: {len(lineage)} lineage-only manifest(s) (no files): "
                  + ", ".join(lineage))
    else:
        store = _store(args, load_config(args.config))
        manifests, where = store.list_all(), store.root
    if not manifests:
        print(f"no artifacts in {where}")
    for m in manifests:
        counts = ", ".join(f"{k}={v}" for k, v in m.counts.items() if not isinstance(v, dict))
        print(f"{m.ref}  {m.created}  {counts}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    store = _store(args, load_config(args.config))
    m = store.resolve(args.ref) if "@" in args.ref else store.latest(args.ref)
    if m is None:
        raise StageError(f"no committed {args.ref} artifact in {store.root}")
    print(m.to_json())
    for stage, fp, upstream in store.lineage(m):
        print(f"  <- {stage}@{fp}" + ("" if upstream else " (missing)"))
    if m.stage == "features":
        from pipelines.card import CARD_MD

        card = store.path(m.stage, m.fingerprint) / CARD_MD
        print(card.read_text() if card.is_file() else
              f"no dataset card: {m.ref} was built before cards existed")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    from pipelines.artifacts.transfer import newest_chain, push

    store = _store(args, load_config(args.config))
    manifests = ([store.resolve(r) for r in args.refs] if args.refs
                 else newest_chain(store, STAGES))
    r = push(store, args.dest, manifests, force=args.force)
    for ref in r.artifacts:
        print(f"{ref}: pushed")
    for ref in r.unchanged:
        print(f"{ref}: already at {storage.redact(args.dest)}")
    if r.lineage_only:
        print(f"lineage manifests: {', '.join(r.lineage_only)}")
    print(r.line())
    return 0


def cmd_pull(args: argparse.Namespace) -> int:
    from pipelines.artifacts.transfer import pull

    store = _store(args, load_config(args.config))
    r = pull(store, args.src, args.ref, with_upstream=args.with_upstream, force=args.force)
    for ref in r.artifacts:
        print(f"{ref}: pulled")
    for ref in r.unchanged:
        print(f"{ref}: already here")
    if r.lineage_only:
        print(f"not pulled (only their manifests are at {storage.redact(args.src)}): "
              f"{', '.join(r.lineage_only)}")
    print(r.line())
    return 0


def cmd_select(args: argparse.Namespace) -> int:
    from pipelines.selection import select_where

    store = _store(args, load_config(args.config))
    features = store.resolve(args.ref)
    evaluate = store.resolve(args.evaluate) if args.evaluate else None
    m, hit = select_where(store, features, args.where, args.table, evaluate)
    print(f"{m.ref}: {m.counts['samples']} samples of {features.ref} "
          f"{json.dumps(m.counts['samples_by_split'], sort_keys=True)}"
          + (" (already there)" if hit else ""))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    if args.store:
        from pipelines.artifacts.remote import RemoteStore

        remote = RemoteStore(args.store)
        manifests = [remote.resolve(args.ref)] if args.ref else remote.list_all()
        problems = {m.ref: remote.verify(m) for m in manifests}
        return _print_verdicts(problems)
    store = _store(args, load_config(args.config))
    if args.ref:
        m = store.resolve(args.ref) if "@" in args.ref else store.latest(args.ref)
        if m is None:
            raise StageError(f"no committed {args.ref} artifact in {store.root}")
        problems = {m.ref: store.verify(m.stage, m.fingerprint)}
    else:
        problems = store.verify_all()
    return _print_verdicts(problems)


def _print_verdicts(problems: dict[str, list[str]]) -> int:
    bad = 0
    for ref, issues in sorted(problems.items()):
        print(f"{ref}: {'ok' if not issues else '; '.join(issues)}")
        bad += bool(issues)
    return 1 if bad else 0


def cmd_synth(args: argparse.Namespace) -> int:
    from womd_curation.synthetic import SyntheticConfig, generate_shards

    paths = generate_shards(Path(args.out), SyntheticConfig(
        num_scenarios=args.scenarios, num_shards=args.shards, seed=args.seed, size=args.size))
    print(f"wrote {args.scenarios} scenarios into {len(paths)} shards under {args.out}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from pipelines.plots import plot_store_samples

    store = _store(args, load_config(args.config))
    m = store.resolve(args.ref) if "@" in args.ref else store.latest(args.ref)
    if m is None or m.stage != "features":
        raise StageError(f"no committed features artifact {args.ref!r} in {store.root}")
    paths = plot_store_samples(store, m, Path(args.out), args.n, args.split)
    print(f"wrote {len(paths)} figures to {args.out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from pipelines.export import export_predictions
    from womd_curation.submission import SubmissionInfo

    store = _store(args, load_config(args.config))
    info = SubmissionInfo(account_name=args.account_name, unique_method_name=args.method_name,
                          authors=tuple(args.authors), affiliation=args.affiliation,
                          description=args.description, method_link=args.method_link)
    r = export_predictions(store, Path(args.out), args.ref, args.model, args.split,
                           args.scores, info)
    print(f"wrote {r.path} ({r.bytes} bytes): {r.scenarios} scenarios, {r.objects} objects, "
          f"{r.trajectories} trajectories of 16 points at 2 Hz, global frame ({r.model}, "
          f"{r.split})")
    if r.check_samples:
        same = r.check_max_abs_diff_m <= 1e-6
        print(f"{'reproduced' if same else 'WARNING: did not reproduce'} evaluate's samples: "
              f"minADE (K = 6) of {r.check_samples} samples within "
              f"{r.check_max_abs_diff_m:.2e} m of results.parquet"
              + ("" if same else " (another device or torch build than evaluate's?)"))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipelines.demo import DEMO_SCENARIOS, run_demo

    return run_demo(Path(args.out), scenarios=args.scenarios or DEMO_SCENARIOS,
                    workers=args.workers, scale=args.scale, steps=args.steps)


def cmd_report(args: argparse.Namespace) -> int:
    from pipelines.report import write_report

    store = _store(args, load_config(args.config))
    path = write_report(store, Path(args.out), args.ref)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


COMMANDS = {"run": cmd_run, "ls": cmd_ls, "show": cmd_show, "verify": cmd_verify,
            "synth": cmd_synth, "demo": cmd_demo, "plot": cmd_plot,
            "export-predictions": cmd_export, "push": cmd_push, "pull": cmd_pull,
            "select": cmd_select, "report": cmd_report}


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (so captured output stays captured)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def main(argv: list[str] | None = None) -> int:
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("pipelines: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except ConfigError as e:
        print(f"pipelines: config error: {e}", file=sys.stderr)
        return 2
    except (WomdError, StageError, ArtifactError, RuntimeError) as e:
        print(f"pipelines: error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # e.g. `pipelines show ... | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("pipelines: interrupted; finished shards are kept and a rerun resumes", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
