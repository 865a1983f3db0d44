"""`pipelines run` under torchrun: rank 0 alone runs the stages that are not train.

``torchrun --nproc-per-node N -m pipelines run all ...`` starts N copies of the command. Train
uses every rank (``pipelines.stages.train``); every other stage (curate .. latents, evaluate)
runs in rank 0 alone, while the other ranks wait, then read the manifests rank 0 committed
(the artifact store must be a filesystem every rank sees, as train's inputs already are). A
stage that fails in rank 0 fails every rank with one line naming it.

The waiting ranks wait in a gloo group of their own with a timeout of :data:`WAIT_S`: the
process group's own timeout (``train.dist_timeout_s``, minutes) is for peers that hang
inside a training step, not for a data stage that takes hours. A rank 0 that dies is seen at
once (its connections close, and torchrun stops the others).

Only imported where torchrun's ``WORLD_SIZE`` is above 1 (it imports torch); a plain run
never imports it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from models import distributed
from pipelines.artifacts import ArtifactError, ArtifactStore, Manifest
from pipelines.stages import train
from pipelines.stages.base import StageError

log = logging.getLogger("pipelines")

WAIT_S = 72 * 3600.0  # how long a rank waits for rank 0's stage (a full WOMD curate: hours)

Results = list[tuple[Manifest, bool]]


@dataclass(frozen=True)
class RankGate:
    """Runs a stage in rank 0 and hands its artifacts to the other ranks."""

    place: distributed.Dist
    group: Any  # the waiting group (models.distributed.waiting_group)

    @classmethod
    def join(cls, train_section: dict[str, Any], wait_s: float = WAIT_S) -> RankGate:
        """Join torchrun's process group (as the train stage does) and make the waiting
        group: every rank calls this, in the same order, before any stage runs."""
        train.check_config(train_section)
        place, _ = train.join_ranks(train_section)
        return cls(place, distributed.waiting_group(place, wait_s))

    def __enter__(self) -> RankGate:
        return self

    def __exit__(self, *exc: object) -> None:
        """Leave the process group. One still live at exit aborted the process ("terminate
        called without an active exception", SIGABRT) in 3 of 16 torchrun runs once the
        command exited without the GC's last sweep (:func:`pipelines.command.entry`), which
        had destroyed it before; 0 of 30 with this."""
        distributed.shutdown()

    def run_in_rank0(self, name: str, work: Callable[[], Results],
                     store: ArtifactStore) -> tuple[Results, bool]:
        """(the stage's results, whether this rank ran it): rank 0 runs ``work()``; the
        others get the (stage, fingerprint, cache hit) of what it committed and read those
        manifests from `store`."""
        if self.place.is_main:
            try:
                results = work()
            except BaseException as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                distributed.broadcast({"error": first}, self.place, self.group)
                # until the others have said why they stop (torchrun stops them when rank 0
                # exits, maybe before they could)
                distributed.broadcast(None, self.place, self.group)
                raise
            distributed.broadcast({"refs": [(m.stage, m.fingerprint, hit) for m, hit in results]},
                                  self.place, self.group)
            return results, True
        message = distributed.broadcast(None, self.place, self.group)
        if "error" in message:
            log.error("error: rank %d: %s failed in rank 0 (%s); this rank ran none of it",
                      self.place.rank, name, message["error"])
            distributed.broadcast(None, self.place, self.group)
            raise SystemExit(1)      # said above, in the CLI's one-line form
        try:
            return [(store.load_manifest(stage, fp), hit)
                    for stage, fp, hit in message["refs"]], False
        except ArtifactError as e:
            raise StageError(f"rank {self.place.rank}: {e} (rank 0 committed it: every rank "
                             f"must see the same artifact store)") from None
