"""The stage graph, in run order. Each stage module has `STAGE`, `SCHEMA_VERSION` and
`run(ctx) -> (Manifest, cache_hit)`.

`STAGES` maps a stage name to its module and imports the module on first access, so that
naming the stages (the CLI's parser, `pipelines --help`) imports none of them, and a data
stage never imports torch (which only train and evaluate need).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from types import ModuleType

STAGE_NAMES = ("curate", "features", "stats", "pca", "latents", "train", "evaluate",
               "simulate")


class _Stages(Mapping[str, ModuleType]):
    """{name: module} in run order; a module is imported when it is first looked up."""

    def __getitem__(self, name: str) -> ModuleType:
        if name not in STAGE_NAMES:
            raise KeyError(name)
        return importlib.import_module(f"pipelines.stages.{name}")

    def __iter__(self) -> Iterator[str]:
        return iter(STAGE_NAMES)

    def __len__(self) -> int:
        return len(STAGE_NAMES)


STAGES: Mapping[str, ModuleType] = _Stages()
