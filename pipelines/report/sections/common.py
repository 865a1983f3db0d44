"""What every section shares: the page context, an artifact's meta block and images, the
section wrapper, a polars snippet."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pipelines.artifacts import Manifest
from pipelines.report import figures
from pipelines.report.chain import BUILD_HINT, Chain, reproduce
from pipelines.report.html import code, config_block, details, escape, image, link

GALLERY_PER_GROUP = 3
"""Samples drawn per (split, maneuver) in the gallery: it bounds the page's size."""
INLINE_TABLE_ROWS = 200
"""A Parquet table of the evaluate artifact with at most this many rows is shown whole."""
IMAGE_SUFFIXES = tuple(figures.MIME)
SPLIT_ORDER = ("training", "validation", "heldout", "testing")
MANEUVERS = ("straight", "left", "right", "u_turn", "stationary")


@dataclass(frozen=True)
class Context:
    chain: Chain
    out_dir: Path

    def path(self, m: Manifest, rel: str = "") -> Path:
        p = self.chain.store.path(m.stage, m.fingerprint)
        return p / rel if rel else p

    def href(self, m: Manifest, rel: str = "") -> str:
        """A link to an artifact's file relative to the page (it opens from disk)."""
        target = self.path(m, rel).resolve()
        return Path(os.path.relpath(target, self.out_dir.resolve())).as_posix()


def split_key(s: str) -> tuple[int, str]:
    return (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s)


def meta(ctx: Context, m: Manifest) -> str:
    """Fingerprint, times, the reproducing command, the config and the files of an artifact."""
    command, exact = reproduce(ctx.chain.store, m)
    check = ("its config resolves to this manifest's exactly" if exact else
             "not checked: the manifest's config does not resolve from `--set` values")
    top = sorted({f.split("/", 1)[0] for f in m.files})
    files = ", ".join(link(ctx.href(m, f), f + ("/" if any(g.startswith(f + "/")
                                                              for g in m.files) else ""))
                      for f in top)
    inputs = ", ".join(f"<code>{escape(k)}@{escape(v[:12])}</code>"
                       for k, v in sorted(m.input_refs().items())) or "raw shards"
    return (f'<div class="meta"><p><b><code>{escape(m.ref)}</code></b> &middot; created '
            f"{escape(m.created)} &middot; built in {m.wall_time_s:.1f} s &middot; "
            f"{m.total_bytes / 1e6:.2f} MB in {len(m.files)} files &middot; inputs: {inputs}"
            f"</p><p>files: {files} ({link(ctx.href(m, 'manifest.json'), 'manifest.json')})</p>"
            f"<p>reproduce ({escape(check)}):</p>{code(command)}"
            f"{details('config', config_block(m.config))}</div>")


def artifact_images(ctx: Context, m: Manifest, skip: tuple[str, ...] = ()) -> str:
    """Every image file the artifact holds, embedded."""
    out = [image(figures.file_uri(ctx.path(m, f)), f, f"{f} ({m.ref})")
           for f in sorted(m.files) if f.lower().endswith(IMAGE_SUFFIXES) and f not in skip]
    return f'<div class="figs">{"".join(out)}</div>' if out else ""


def split_banner(m: Manifest, verb: str) -> str:
    """Which split an evaluate or simulate artifact `verb` (e.g. "Scored") on, and whether
    it is the held-out one, where no setting was chosen."""
    from womd_curation.sources import HELDOUT_SPLIT

    split = m.counts.get("split", m.config.get("split", "?"))
    if split == HELDOUT_SPLIT:
        return (f'<p class="heldout">{verb} on the <b>{escape(split)}</b> split: held out, no '
                "setting was chosen on it.</p>")
    return (f'<p class="warn">{verb} on the <b>{escape(split)}</b> split (not the held-out '
            "split: settings may have been chosen on it).</p>")


def section(stage: str, title: str, body: str) -> str:
    return f'<section id="sec-{escape(stage)}"><h2>{escape(title)}</h2>{body}</section>'


def missing_section(stage: str) -> str:
    return section(stage, f"{stage}: missing", f'<p class="warn">This chain has no {stage} '
                    f"artifact. Build it with <code>{escape(BUILD_HINT.get(stage, stage))}"
                    "</code>.</p>")


def snippet(path: Path, expr: str) -> str:
    return code(f'import polars as pl\ndf = pl.scan_parquet("{path}")\n{expr}', "python")
