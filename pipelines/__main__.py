"""`python -m pipelines ...` = the `pipelines` command (what `torchrun -m pipelines run train`
launches in every rank)."""

from pipelines.command import entry

raise SystemExit(entry())
