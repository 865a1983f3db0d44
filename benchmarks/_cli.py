"""The benchmarks' command line: `--help` prints the script's docstring (what it measures and
how) and every option with its default."""

from __future__ import annotations

import argparse


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def parser(doc: str | None) -> argparse.ArgumentParser:
    """An ArgumentParser whose description is `doc` (the script's __doc__), kept as written."""
    return argparse.ArgumentParser(description=doc, formatter_class=_Formatter)


def store_options(p: argparse.ArgumentParser, split: str) -> None:
    """--artifacts, --set and --split: a store the simulate stage can run on, as on the
    command line (the closed-loop benchmarks)."""
    p.add_argument("--artifacts", required=True, help="the artifact store")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="configuration overrides, as `pipelines run --set`")
    p.add_argument("--split", default=split, help="the split rolled out")


def simulate_setup(args: argparse.Namespace, *overrides: str):
    """`pipelines.stages.simulate.setup` on the store of `store_options`, with its `--set`,
    `--split` and then `overrides` (STAGE.KEY=VALUE)."""
    from pipelines.artifacts import ArtifactStore
    from pipelines.config import load_config
    from pipelines.stages.base import RunContext
    from pipelines.stages.simulate import setup

    config = load_config(None, [*args.set, f"simulate.split={args.split}", *overrides])
    return setup(RunContext(store=ArtifactStore(args.artifacts), config=config))
