"""`pipelines report`: one self-contained HTML page for a chain of artifacts.

The page (``index.html``) holds the lineage diagram, the curation accounting, the sample
store with a gallery filterable by maneuver and split, the PCA analysis, the training curves,
the evaluation tables (every experiment and metric of ``summary.json``, minADE by maneuver),
the closed-loop tables and rollouts of a simulate artifact on the chain's models and data
(chain.FOLLOWERS) and every figure the artifacts hold. Each section names its artifact's
fingerprint, config and the `pipelines run` command that rebuilds it, and links to its
Parquet / Zarr files with a polars snippet. Images are embedded as data URIs, the style and
the filter script are inline: the page opens from disk, offline, with no request beyond
itself. A chain with missing stages gives a page that names them.

    from pipelines.report import write_report
    path = write_report(ArtifactStore("artifacts"), Path("report"))            # newest chain
    path = write_report(store, Path("report"), "evaluate@94b8")                # behind one

Modules: ``chain`` (which artifacts, how to rebuild each), ``sections`` (one per stage:
``sections.data``, ``sections.fitting``, ``sections.evaluation``, ``sections.simulate`` on
``sections.common``),
``lineage`` (the SVG diagram), ``figures`` (matplotlib -> PNG data URIs), ``html``
(escaping, tables, the page template ``page.html`` / ``page.css`` / ``page.js``).
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

from pipelines.artifacts import ArtifactStore
from pipelines.artifacts.fsutil import atomic_write_bytes
from pipelines.report import sections
from pipelines.report.chain import Chain, resolve_chain
from pipelines.report.html import escape, page
from pipelines.report.lineage import lineage_svg

PAGE_NAME = "index.html"
DEMO_PAGE_LIMIT_BYTES = 5_000_000
"""The stated size bound of the demo chain's page (tests/test_report.py checks a chain's)."""

TITLES = {"curate": "curation", "features": "sample store", "stats": "stats", "pca": "PCA",
          "latents": "latents", "train": "training", "evaluate": "evaluation",
          "simulate": "closed loop"}


def _overview(chain: Chain) -> str:
    t = chain.target
    lines = [f"<p>Artifact store <code>{escape(str(chain.store.root))}</code>; "
             + (f"the chain behind <code>{escape(t.ref)}</code>." if t else "it is empty.")
             + f" Written {datetime.now(timezone.utc).isoformat(timespec='seconds')}.</p>"]
    if chain.missing:
        items = "".join(f'<li class="missing-stage"><b>{escape(s)}</b>: build it with '
                        f"<code>{escape(sections.BUILD_HINT[s])}</code></li>"
                        for s in chain.missing)
        lines.append(f'<div class="warn" id="missing-stages"><p>Missing stages in this chain: '
                     f"<b>{escape(', '.join(chain.missing))}</b>.</p><ul>{items}</ul></div>")
    if chain.dangling:
        lines.append(f'<p class="warn">Inputs named by a manifest but no longer in the store: '
                     f"{escape(', '.join(chain.dangling))}.</p>")
    lines.append(f'<div class="lineage">{lineage_svg(chain)}</div><p class="meta">Arrows: '
                 'inputs, without those another path implies (each manifest lists all its '
                 'inputs); a box links to its section.</p>')
    return f'<section id="sec-lineage"><h2>Lineage</h2>{"".join(lines)}</section>'


def _stage_section(ctx: sections.Context, stage: str) -> str:
    ms = ctx.chain.artifacts.get(stage)
    if not ms:
        return sections.missing_section(stage)
    one: dict[str, Callable[[sections.Context, object], str]] = {
        "curate": sections.curation, "features": sections.sample_store,
        "stats": sections.stats, "pca": sections.pca, "latents": sections.latents,
        "evaluate": sections.evaluation, "simulate": sections.closed_loop}
    if stage == "train":
        return sections.training(ctx, ms)
    if stage in one:
        return "".join(one[stage](ctx, m) for m in ms)
    return sections.generic(ctx, ms)


def render_report(store: ArtifactStore, out_dir: Path, ref: str | None = None) -> str:
    """The page's HTML for the chain behind ``ref`` (default: the newest chain)."""
    chain = resolve_chain(store, ref)
    ctx = sections.Context(chain, Path(out_dir))
    stages = chain.display_order()
    body = [_overview(chain)] + [_stage_section(ctx, s) for s in stages]
    nav = [("sec-lineage", "lineage")] + [(f"sec-{s}", TITLES.get(s, s)) for s in stages]
    if "features" in chain.artifacts:
        nav.insert(3, ("sec-gallery", "gallery"))
    title = f"Chain report: {chain.target.ref}" if chain.target else "Chain report: empty store"
    return page(title, nav, "\n".join(body))


def write_report(store: ArtifactStore, out_dir: Path, ref: str | None = None) -> Path:
    """Write ``out_dir/index.html`` (atomically) and return its path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / PAGE_NAME
    atomic_write_bytes(path, render_report(store, out_dir, ref).encode("utf-8"))
    return path
