"""What every stage shares: the run context, and fingerprint -> cache hit -> build -> commit."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pipelines.artifacts import ArtifactStore, ArtifactWriter, Manifest, fingerprint
from pipelines.execution import Execution

log = logging.getLogger("pipelines")


class StageError(Exception):
    """A stage cannot run as asked (missing upstream artifact, bad input); one line."""


@dataclass(frozen=True)
class RunContext:
    """Everything a stage run needs besides its own config section.

    Attributes:
        store: the artifact store.
        config: the whole resolved configuration {stage: {key: value}}.
        execution: where per-shard tasks run.
        input: `--input` path (raw shards; curate only).
        split: `--split` name, or None to take it from the folder.
        upstream: explicit `--from STAGE@FINGERPRINT` choices, by stage.
        force: recompute even on a cache hit.
        on_error: "fail" or "skip" for corrupt input records.
    """

    store: ArtifactStore
    config: Mapping[str, Mapping[str, Any]]
    execution: Execution = Execution()
    input: str | None = None
    split: str | None = None
    upstream: Mapping[str, str] = field(default_factory=dict)
    force: bool = False
    on_error: str = "fail"

    def section(self, stage: str) -> dict[str, Any]:
        return dict(self.config.get(stage, {}))

    def upstream_manifest(self, stage: str) -> Manifest:
        """The artifact of `stage` to consume: the `--from` choice, else the newest."""
        ref = self.upstream.get(stage)
        if ref is not None:
            return self.store.resolve(ref)
        manifest = self.store.latest(stage)
        if manifest is None:
            raise StageError(f"no committed {stage} artifact in {self.store.root}: "
                             f"run `pipelines run {stage}` first")
        return manifest


def build_artifact(ctx: RunContext, stage: str, schema_version: int, config: dict[str, Any],
                   inputs: dict[str, Any], build: Callable[[ArtifactWriter], dict[str, Any]],
                   extra: dict[str, Any] | None = None) -> tuple[Manifest, bool]:
    """Return the committed artifact for (stage, config, inputs), building it if needed.

    `build(writer)` writes the artifact's files into `writer.out_dir` (using partials for
    resumable work) and returns its counts. Returns (manifest, cache_hit).
    """
    fp = fingerprint(stage, schema_version, config, inputs)
    if not ctx.force and ctx.store.exists(stage, fp):
        ctx.store.tidy(stage, fp)
        return ctx.store.load_manifest(stage, fp), True
    t0 = time.monotonic()
    with ctx.store.writer(stage, fp, force=ctx.force) as writer:
        if writer.existing is not None and not ctx.force:  # another process just built it
            return writer.existing, True
        counts = build(writer)
        manifest = writer.commit(schema_version=schema_version, config=config, inputs=inputs,
                                 counts=counts, wall_time_s=time.monotonic() - t0,
                                 extra=extra)
    return manifest, False
