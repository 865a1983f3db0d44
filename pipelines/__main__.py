"""`python -m pipelines ...` = the `pipelines` command (what `torchrun -m pipelines run train`
launches in every rank)."""

from pipelines.cli import entry

raise SystemExit(entry())
