"""HTML building blocks of the report page (standard library only: html.escape, string.Template).

Every value that comes from an artifact is escaped; the page has no external reference (no
CDN, no font, no request): styles and the filter script are inline, images are data URIs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from html import escape
from importlib import resources
from string import Template
from typing import Any


def fmt(v: Any, digits: int = 3) -> str:
    """A table cell: floats with ``digits`` decimals, None / NaN as "-"."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    if isinstance(v, int):
        return f"{v:,}" if abs(v) >= 10_000 else str(v)
    return str(v)


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]], *, table_id: str | None = None,
          row_attrs: Sequence[Mapping[str, str]] | None = None, digits: int = 3,
          caption: str | None = None) -> str:
    """A table; numeric cells carry their full value in ``data-value`` and align right."""
    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = []
    for i, row in enumerate(rows):
        attrs = "".join(f' {escape(k)}="{escape(v)}"'
                        for k, v in (row_attrs[i] if row_attrs else {}).items())
        cells = []
        for v in row:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                raw = "" if isinstance(v, float) and math.isnan(v) else repr(v)
                cells.append(f'<td class="num" data-value="{raw}">{escape(fmt(v, digits))}</td>')
            else:
                cells.append(f"<td>{escape(fmt(v, digits))}</td>")
        body.append(f"<tr{attrs}>{''.join(cells)}</tr>")
    ident = f' id="{escape(table_id)}"' if table_id else ""
    cap = f"<caption>{escape(caption)}</caption>" if caption else ""
    return (f'<div class="scroll"><table{ident}>{cap}<thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table></div>")


def image(uri: str, alt: str, caption: str | None = None, cls: str = "fig") -> str:
    cap = f"<figcaption>{escape(caption)}</figcaption>" if caption else ""
    return f'<figure class="{cls}"><img src="{uri}" alt="{escape(alt)}">{cap}</figure>'


def code(text: str, cls: str = "") -> str:
    return f'<pre class="code {cls}"><code>{escape(text)}</code></pre>'


def details(summary: str, body_html: str, open_: bool = False) -> str:
    return (f"<details{' open' if open_ else ''}><summary>{escape(summary)}</summary>"
            f"{body_html}</details>")


def link(href: str, text: str) -> str:
    return f'<a href="{escape(href)}">{escape(text)}</a>'


def config_block(config: Mapping[str, Any]) -> str:
    return code(json.dumps(config, indent=2, sort_keys=True, allow_nan=True), "json")


def para(text: str) -> str:
    return f"<p>{escape(text)}</p>"


def page(title: str, nav: Sequence[tuple[str, str]], body: str) -> str:
    """The whole document: ``nav`` is [(anchor id, label)]."""
    files = resources.files("pipelines.report")
    template = Template(files.joinpath("page.html").read_text())
    links = "".join(f'<a href="#{escape(a)}">{escape(t)}</a>' for a, t in nav)
    return template.substitute(title=escape(title), nav=links, body=body,
                               style=files.joinpath("page.css").read_text(),
                               script=files.joinpath("page.js").read_text())
