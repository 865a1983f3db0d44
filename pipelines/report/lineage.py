"""The lineage diagram: an inline SVG, one column per stage, arrows along the inputs."""

from __future__ import annotations

from html import escape

from pipelines.report.chain import Chain

COL_W, NODE_W, NODE_H, GAP_Y, PAD, HEAD = 168, 144, 46, 16, 12, 40


def _node(x: float, y: float, title: str, sub: str, href: str | None, missing: bool) -> str:
    style = ('fill="#fbeaea" stroke="#a33" stroke-dasharray="5 3"' if missing
             else 'fill="#eaf2fb" stroke="#3b6ea5"')
    box = (f'<rect x="{x:.0f}" y="{y:.0f}" width="{NODE_W}" height="{NODE_H}" rx="6" '
           f'{style}/>'
           f'<text x="{x + NODE_W / 2:.0f}" y="{y + 19:.0f}" text-anchor="middle" '
           f'font-size="13" font-weight="600">{escape(title)}</text>'
           f'<text x="{x + NODE_W / 2:.0f}" y="{y + 36:.0f}" text-anchor="middle" '
           f'font-size="11" font-family="monospace">{escape(sub)}</text>')
    return f'<a href="{escape(href)}">{box}</a>' if href else box


def _train_label(m) -> str:
    mc = m.config.get("model", {})
    return f"{mc.get('model', '?')}/{mc.get('goal', '?')}"


def _reduced_edges(chain: Chain) -> list[tuple[str, str]]:
    """Input edges between the chain's artifacts, without those another path implies (the
    transitive reduction: train's features and pca inputs are implied by its latents)."""
    present = {m.ref for ms in chain.artifacts.values() for m in ms}
    edges = set()
    for ms in chain.artifacts.values():
        for m in ms:
            if m.stage == "curate":
                edges.add(("shards", m.ref))
            for key, fp in m.input_refs().items():
                if (src := f"{key.split('.', 1)[0]}@{fp}") in present:
                    edges.add((src, m.ref))

    def reaches(a: str, b: str, skip: tuple[str, str]) -> bool:
        todo, seen = [a], {a}
        while todo:
            x = todo.pop()
            for e in edges:
                if e[0] == x and e != skip and e[1] not in seen:
                    if e[1] == b:
                        return True
                    seen.add(e[1])
                    todo.append(e[1])
        return False

    return sorted(e for e in edges if not reaches(e[0], e[1], e))


def lineage_svg(chain: Chain) -> str:
    """shards -> curate -> ... -> train x n -> evaluate; missing stages dashed red."""
    columns: list[list[tuple[str, str, str | None, bool, str]]] = []  # (key, title, sub...)
    shards = chain.one("curate")
    n_shards = len(shards.inputs.get("shards", [])) if shards else 0
    columns.append([("shards", "shards", f"{n_shards} files" if shards else "?", None, False)])
    stages = chain.display_order()
    for stage in stages:
        ms = chain.artifacts.get(stage, [])
        if not ms:
            columns.append([(f"{stage}@missing", stage, "missing", f"#sec-{stage}", True)])
            continue
        columns.append([(m.ref, _train_label(m) if stage == "train" else stage,
                         m.fingerprint[:12], f"#sec-{stage}", False) for m in ms])
    rows = max(len(c) for c in columns)
    height = 2 * PAD + HEAD + rows * NODE_H + (rows - 1) * GAP_Y
    width = 2 * PAD + (len(columns) - 1) * COL_W + NODE_W
    pos: dict[str, tuple[float, float]] = {}
    nodes = []
    heads = ["shards", *stages]
    for ci, col in enumerate(columns):
        top = HEAD + (height - HEAD - (len(col) * NODE_H + (len(col) - 1) * GAP_Y)) / 2
        label = heads[ci] + (f" x {len(col)}" if len(col) > 1 else "")
        nodes.append(f'<text x="{PAD + ci * COL_W + NODE_W / 2:.0f}" y="{PAD + 12}" '
                     f'text-anchor="middle" font-size="12" fill="#555">{escape(label)}</text>')
        for ri, (key, title, sub, href, missing) in enumerate(col):
            x, y = PAD + ci * COL_W, top + ri * (NODE_H + GAP_Y)
            pos[key] = (x, y)
            nodes.append(_node(x, y, title, sub, href, missing))
    edges = []

    def edge(a: str, b: str, dashed: bool = False) -> None:
        """A straight arrow to the next column; over the columns between, an arc above."""
        (x0, y0), (x1, y1) = pos[a], pos[b]
        x0, y0, x1, y1 = x0 + NODE_W, y0 + NODE_H / 2, x1 - 2, y1 + NODE_H / 2
        dash = ' stroke-dasharray="4 3"' if dashed else ""
        if x1 - x0 <= COL_W:
            d = f"M {x0:.0f} {y0:.0f} L {x1:.0f} {y1:.0f}"
        else:
            lift = HEAD - 6 - (x1 - x0) / COL_W * 3
            d = (f"M {x0 - NODE_W / 2:.0f} {y0 - NODE_H / 2:.0f} C "
                 f"{x0 - NODE_W / 2:.0f} {lift:.0f} {x1 - 12:.0f} {lift:.0f} "
                 f"{x1:.0f} {y1:.0f}")
        edges.append(f'<path d="{d}" fill="none" stroke="#777" stroke-width="1.2" '
                     f'marker-end="url(#arrow)"{dash}/>')

    for a, b in _reduced_edges(chain):
        edge(a, b)
    # a missing stage: dashed arrows from the column before it and to the column after it
    for ci, col in enumerate(columns):
        if col[0][4]:
            for prev in columns[ci - 1]:
                edge(prev[0], col[0][0], dashed=True)
            if ci + 1 < len(columns):
                for nxt in columns[ci + 1]:
                    edge(col[0][0], nxt[0], dashed=True)
    marker = ('<defs><marker id="arrow" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" '
              'markerHeight="7" orient="auto-start-reverse"><path d="M 0 0 L 10 5 L 0 10 z" '
              'fill="#666"/></marker></defs>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width:.0f} {height:.0f}" '
            f'role="img" aria-label="artifact lineage">{marker}{"".join(edges)}'
            f'{"".join(nodes)}</svg>')
