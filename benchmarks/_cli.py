"""The benchmarks' command line: `--help` prints the script's docstring (what it measures and
how) and every option with its default."""

from __future__ import annotations

import argparse


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def parser(doc: str | None) -> argparse.ArgumentParser:
    """An ArgumentParser whose description is `doc` (the script's __doc__), kept as written."""
    return argparse.ArgumentParser(description=doc, formatter_class=_Formatter)
