"""One HTML section per stage of a chain, from its manifest and its files (polars, zarr).

Modules: ``common`` (the page context, an artifact's meta block), ``data`` (curation, the
sample store, the gallery), ``fitting`` (stats, PCA, latents, training), ``evaluation``
(the evaluation, and a stage the report does not know), ``simulate`` (the closed loop).
"""

from pipelines.report.chain import BUILD_HINT
from pipelines.report.sections.common import Context, missing_section
from pipelines.report.sections.data import curation, sample_store
from pipelines.report.sections.evaluation import evaluation, generic
from pipelines.report.sections.fitting import latents, pca, stats, training
from pipelines.report.sections.simulate import closed_loop

__all__ = ["BUILD_HINT", "Context", "closed_loop", "curation", "evaluation", "generic",
           "latents", "missing_section", "pca", "sample_store", "stats", "training"]
