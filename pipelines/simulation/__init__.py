"""The `simulate` stage's parts: its runs (:mod:`.runs`), the per-shard task (:mod:`.task`),
its tables (:mod:`.tables`) and figures (:mod:`.figures`)."""
