"""`pipelines report`: the page of a small whole chain, its reproducing commands, chains with
missing stages, and the page in a real browser (Chromium through playwright; skipped with the
reason where either is missing)."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import tempfile
from html import unescape
from html.parser import HTMLParser
from pathlib import Path

import pytest

from pipelines.artifacts import ArtifactStore, fingerprint
from pipelines.cli import main
from pipelines.report import DEMO_PAGE_LIMIT_BYTES, PAGE_NAME
from pipelines.report.chain import ORDER, reproduce, resolve_chain
from pipelines.report.html import fmt
from womd_curation.synthetic import SyntheticConfig, generate_shards

TRAIN = ["--set", "train.preset=demo", "--set", "train.steps=2", "--no-progress"]
EVALUATE = ["--set", "evaluate.split=heldout", "--set", "evaluate.sweep_steps=[2, 4]",
            "--set", "evaluate.num_steps=4", "--set", "evaluate.k=6", "--set",
            "evaluate.k_womd=3"]
SIMULATE = ["--set", "simulate.split=heldout", "--set", "simulate.max_samples=3",
            "--set", 'simulate.agents=["log"]', "--set", "simulate.replan_sweep=[]",
            "--set", "simulate.k=2", "--set", "simulate.num_steps=2",
            "--set", "simulate.figure_scenes=2", "--workers", "1"]
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def _run(*args: str | Path) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Path:
    """A whole small chain: 32 training, 8 validation and 8 held-out scenarios, the three
    models at 2 steps, every experiment on the held-out split (cheap settings)."""
    root = tmp_path_factory.mktemp("report")
    for split, n, seed in (("training", 32, 31), ("validation", 8, 32), ("heldout", 8, 33)):
        generate_shards(root / "in" / split, SyntheticConfig(num_scenarios=n, num_shards=1,
                                                             seed=seed))
    art = root / "art"
    assert _run("run", "data", "--input", root / "in", "--artifacts", art, "--workers", "1",
                "--no-progress") == 0
    for model, goal in (("diffusion", "route"), ("diffusion", "endpoint"), ("bc_mlp", "route")):
        assert _run("run", "train", "--artifacts", art, *TRAIN, "--set", f"train.model={model}",
                    "--set", f"train.goal={goal}") == 0
    assert _run("run", "evaluate", "--artifacts", art, *TRAIN, *EVALUATE) == 0
    return art


@pytest.fixture(scope="module")
def page(chain, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("page")
    assert _run("report", "--artifacts", chain, "--out", out) == 0
    return out / PAGE_NAME


class _Refs(HTMLParser):
    """Every src / href of the page and the text of each table cell by table id."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href"):
                self.refs.append((tag, k, v or ""))
            if k == "id":
                self.ids.add(v or "")


def test_page_holds_every_stage_with_fingerprint_config_and_command(chain, page, capsys):
    html = page.read_text()
    assert page.stat().st_size < DEMO_PAGE_LIMIT_BYTES
    store = ArtifactStore(chain)
    c = resolve_chain(store)
    assert c.target.stage == "evaluate" and not c.missing and not c.dangling
    assert len(c.artifacts["train"]) == 3
    for stage in ORDER:
        assert f'id="sec-{stage}"' in html
        for m in c.artifacts[stage]:
            assert m.ref in html                              # fingerprint of each artifact
            command, exact = reproduce(store, m)
            assert exact, command
            assert command in unescape(html)
    assert "held out, no setting was chosen on it" in html
    parser = _Refs()
    parser.feed(html)
    for tag, attr, value in parser.refs:   # nothing the page needs lies outside it
        if tag == "img":
            assert value.startswith("data:image/"), value[:40]
        else:
            assert not re.match(r"^[a-z]+://", value), value
    figures = sum(1 for t, _, _ in parser.refs if t == "img")
    files = [f for ms in c.artifacts.values() for m in ms for f in m.files if f.endswith(".png")]
    assert figures >= len(files) + 6                      # theirs + curation, store, training
    assert {"curation", "samples-per-split", "maneuver-mix", "pca-analysis", "training",
            "exp-main", "exp-sweep", "exp-ablation", "by-maneuver", "gallery"} <= parser.ids
    # a link to each Parquet file, relative to the page, that resolves on disk
    for rel in re.findall(r'href="([^"]+\.parquet)"', html):
        assert (page.parent / rel).resolve().is_file(), rel


def test_reproducing_commands_rebuild_the_same_artifacts(chain, capsys):
    store = ArtifactStore(chain)
    for stage, ms in resolve_chain(store).artifacts.items():
        for m in ms:
            command, _ = reproduce(store, m)
            capsys.readouterr()
            assert main(shlex.split(command)[1:] + ["--no-progress"]) == 0, command
            out = capsys.readouterr().out
            assert f"{m.ref}: cache hit" in out, (command, out)


def test_curation_and_store_tables_count_the_parquet_rows(chain, page):
    import polars as pl

    store = ArtifactStore(chain)
    curate = store.latest("curate")
    report = pl.read_parquet(store.path("curate", curate.fingerprint) / "curation.parquet")
    html = page.read_text()
    table = html.split('id="curation"', 1)[1].split("</table>", 1)[0]
    all_row = table.split("<td>all</td>", 1)[1].split("</tr>", 1)[0]
    cells = re.findall(r'data-value="(\d+)"', all_row)
    assert int(cells[0]) == report.height == curate.counts["records"]
    assert int(cells[1]) == int(report["kept"].sum()) == curate.counts["kept"]
    assert int(cells[2]) == curate.counts["rejected"] + curate.counts["corrupt"]


def test_a_chain_with_missing_stages_names_them(chain, tmp_path, capsys):
    stats = ArtifactStore(chain).latest("stats")
    assert _run("report", "--artifacts", chain, "--out", tmp_path / "a", stats.ref) == 0
    html = (tmp_path / "a" / PAGE_NAME).read_text()
    assert "Missing stages in this chain: <b>pca, latents, train, evaluate</b>" in html
    assert 'id="sec-features"' in html and "This chain has no evaluate artifact" in html
    # an input removed from the store: its stage is missing, and so is stats, which only
    # the removed pca artifact names; the removed input is named
    broken = tmp_path / "broken"
    shutil.copytree(chain, broken)
    pca = ArtifactStore(broken).latest("pca")
    shutil.rmtree(broken / "pca" / pca.fingerprint)
    assert _run("report", "--artifacts", broken, "--out", tmp_path / "b") == 0
    html = (tmp_path / "b" / PAGE_NAME).read_text()
    assert "Missing stages in this chain: <b>stats, pca</b>" in html and pca.ref in html
    assert "no longer in the store" in html
    assert _run("report", "--artifacts", tmp_path / "empty", "--out", tmp_path / "c") == 0
    assert "empty store" in (tmp_path / "c" / PAGE_NAME).read_text()
    capsys.readouterr()
    assert _run("report", "--artifacts", chain, "--out", tmp_path / "d", "pca@ffff") == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("pipelines: error: no committed artifact matches pca@ffff")
    assert "\n" not in err


def test_new_experiments_metrics_and_figures_appear_without_a_code_change(chain, tmp_path):
    """What a later issue adds to the evaluate artifact (an experiment, a metric column, a
    figure, a table) is on the page: it renders what the artifact holds."""
    root = tmp_path / "art"
    shutil.copytree(chain, root)
    store = ArtifactStore(root)
    ev = store.latest("evaluate")
    src = store.path("evaluate", ev.fingerprint)
    summary = json.loads((src / "summary.json").read_text())
    route = summary["experiments"]["main"][-1]
    for k in (6, 3):
        summary["runs"][f"{route}|{k}"]["collision_rate"] = 0.5
        summary["runs"][f"{route}|guided|{k}"] = {**summary["runs"][f"{route}|{k}"],
                                                 "goal": "route (guided)",
                                                 "collision_rate": 0.125 + k}
    summary["experiments"]["guidance"] = [route, f"{route}|guided"]
    config = {**ev.config, "experiment": "guidance"}
    with store.writer("evaluate", fingerprint("evaluate", ev.schema_version, config,
                                              ev.inputs)) as w:
        for f in ev.files:
            shutil.copy(src / f, w.out_dir / f)
        (w.out_dir / "summary.json").write_text(json.dumps(summary))
        shutil.copy(src / "fanout.png", w.out_dir / "guidance_tradeoff.png")
        (w.out_dir / "guidance.json").write_text(json.dumps(
            {"weights": [{"w": 0.0, "collision_rate": 0.5}, {"w": 1.0, "collision_rate": 0.25}]}))
        new = w.commit(schema_version=ev.schema_version, config=config, inputs=ev.inputs,
                       counts=ev.counts, wall_time_s=1.0)
    assert _run("report", "--artifacts", root, "--out", tmp_path / "page", new.ref) == 0
    html = (tmp_path / "page" / PAGE_NAME).read_text()
    table = html.split('id="exp-guidance"', 1)[1].split("</table>", 1)[0]
    assert "<th>collision_rate</th>" in table and "route (guided)" in table
    assert ">6.125<" in table and ">3.125<" in table and ">0.500<" in table
    assert 'alt="guidance_tradeoff.png"' in html
    weights = html.split('id="summary-weights"', 1)[1].split("</table>", 1)[0]
    assert "<th>collision_rate</th>" in weights and ">0.250<" in weights


def test_the_guidance_experiment_shows_each_cost_mix_and_the_no_oracle_headline(page):
    html = page.read_text()
    table = html.split('id="exp-guidance"', 1)[1].split("</table>", 1)[0]
    assert "<th>guidance_costs</th>" in table and "<th>collision_or_offroad_rate</th>" in table
    assert ">no_oracle<" in table and ">all<" in table and ">none<" in table
    assert ("no oracle input (collision, off-road, comfort), K = 6: at w = 4 collision or "
            "off-road ") in unescape(html)


def test_a_model_trained_on_a_selection_is_reproduced_with_it(chain, tmp_path, capsys):
    from pipelines.selection import select_where

    root = tmp_path / "art"
    shutil.copytree(chain, root)
    store = ArtifactStore(root)
    sel, _ = select_where(store, store.latest("features"), "ego_speed_mps > 1")
    assert _run("run", "train", "--artifacts", root, *TRAIN,
                "--set", f"train.selection={sel.ref}") == 0
    model = store.latest("train")
    assert model.inputs["selection"] == sel.fingerprint
    command, exact = reproduce(store, model)
    assert exact and f"train.selection={sel.ref}" in command and "--from selection" not in command
    capsys.readouterr()
    assert main(shlex.split(command)[1:] + ["--no-progress"]) == 0
    assert f"{model.ref}: cache hit" in capsys.readouterr().out
    assert _run("report", "--artifacts", root, "--out", tmp_path / "page", model.ref) == 0
    html = (tmp_path / "page" / PAGE_NAME).read_text()
    assert 'id="sec-selection"' in html and sel.ref in html
    assert "Missing stages in this chain: <b>evaluate</b>" in html   # selection is optional


def test_a_store_with_a_simulate_artifact_gets_the_closed_loop_section(chain, tmp_path,
                                                                       capsys):
    """The simulate artifact on the chain's models joins the chain behind the newest
    evaluate: its tables.md tables, its three figures (the GIF too), its reproducing
    command, which rebuilds it; a chain behind an earlier stage does not show it."""
    import polars as pl

    root = tmp_path / "art"
    shutil.copytree(chain, root)
    assert _run("run", "simulate", "--artifacts", root, *TRAIN, *SIMULATE) == 0
    store = ArtifactStore(root)
    sim = store.latest("simulate")
    c = resolve_chain(store)
    assert c.target.stage == "evaluate" and c.artifacts["simulate"] == [sim]
    assert c.display_order()[-2:] == ["evaluate", "simulate"] and not c.missing
    assert _run("report", "--artifacts", root, "--out", tmp_path / "page") == 0
    html = (tmp_path / "page" / PAGE_NAME).read_text()
    assert 'id="sec-simulate"' in html and 'href="#sec-simulate">closed loop<' in html
    section = html.split('id="sec-simulate"', 1)[1]
    assert sim.ref in section and "held out, no setting was chosen on it" in section
    summary = json.loads((store.path("simulate", sim.fingerprint) / "summary.json")
                         .read_text())
    table = section.split('id="sim-0"', 1)[1].split("</table>", 1)[0]
    rows = [summary["runs"][k] for k in summary["experiments"]["main"]]
    # header + every planner (6) + BC-MLP, diffusion and guided with the safety stop (3)
    assert table.count("<tr>") == 1 + len(rows) == 10
    for row in rows:
        cells = table.split(f"<td>{row['label']}</td>", 1)[1].split("</tr>", 1)[0]
        assert f">{fmt(row['progress'])}<" in cells and f">{fmt(row['score'])}<" in cells
    assert 'id="sim-1"' in section                                    # the replan table
    for name, mime in (("rollouts.png", "png"), ("rollout.gif", "gif"),
                       ("metric_distributions.png", "png")):
        assert name in sim.files
        assert re.search(rf'<img src="data:image/{mime};base64,[^"]+" alt="{name}">', section)
    metrics = pl.read_parquet(store.path("simulate", sim.fingerprint) / "metrics.parquet")
    assert metrics.height == 3 * len(summary["runs"]) and 'metrics.parquet">' in section
    command, _ = reproduce(store, sim)
    assert command in unescape(section) and "simulate.models=train@" in command
    capsys.readouterr()
    assert main(shlex.split(command)[1:] + ["--no-progress"]) == 0, command
    assert f"{sim.ref}: cache hit" in capsys.readouterr().out
    stats = store.latest("stats")
    assert "simulate" not in resolve_chain(store, stats.ref).artifacts


# --- in a real browser -------------------------------------------------------------------

def _chromium() -> str:
    path = os.environ.get("REPORT_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).is_file():
        pytest.skip(f"Chromium not found at {path} (Debian: apt-get install -y chromium; or "
                    f"set REPORT_CHROMIUM)")
    return path


@pytest.fixture(scope="module")
def browser_page(page):
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    executable = _chromium()
    with sync_api.sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
        try:
            context = p.chromium.launch_persistent_context(
                profile, executable_path=executable, args=CHROMIUM_ARGS, headless=True,
                viewport={"width": 1400, "height": 900})
        except sync_api.Error as e:
            pytest.skip(f"Chromium ({executable}) could not be started: "
                        f"{str(e).strip().splitlines()[0]}")
        tab = context.new_page()
        events = {"console": [], "failed": [], "requests": []}
        tab.on("console", lambda m: events["console"].append(f"{m.type}: {m.text}")
               if m.type in ("error", "warning") else None)
        tab.on("pageerror", lambda e: events["console"].append(f"pageerror: {e}"))
        tab.on("requestfailed", lambda r: events["failed"].append(r.url))
        tab.on("request", lambda r: events["requests"].append(r.url))
        tab.goto(page.as_uri(), wait_until="load")
        yield tab, events
        context.close()


def test_page_loads_offline_without_errors_and_every_image_resolves(browser_page, page):
    tab, events = browser_page
    assert events["console"] == [] and events["failed"] == []
    assert [u for u in events["requests"] if not u.startswith("data:")] == [page.as_uri()]
    images = tab.evaluate("Array.from(document.images).map(i => "
                          "[i.alt, i.complete && i.naturalWidth > 0])")
    assert len(images) > 10
    assert [alt for alt, ok in images if not ok] == []


def test_maneuver_and_split_filters_change_the_gallery(browser_page):
    tab, _ = browser_page

    def shown() -> list[tuple[str, str]]:
        return tab.evaluate("Array.from(document.querySelectorAll('#gallery figure'))"
                            ".filter(f => f.offsetParent !== null)"
                            ".map(f => [f.dataset.maneuver, f.dataset.split])")

    everything = shown()
    maneuvers = sorted({m for m, _ in everything})
    assert len(maneuvers) >= 2 and len(everything) == tab.locator("#gallery figure").count()
    for maneuver in maneuvers:
        tab.select_option("#filter-maneuver", maneuver)
        now = shown()
        assert now and {m for m, _ in now} == {maneuver} and len(now) < len(everything)
        assert tab.text_content("#gallery-count") == f"{len(now)} of {len(everything)} " \
                                                     "samples shown"
    tab.select_option("#filter-maneuver", "all")
    tab.select_option("#filter-split", "heldout")
    assert {s for _, s in shown()} == {"heldout"}
    tab.select_option("#filter-split", "all")
    assert shown() == everything


def test_tables_hold_the_numbers_of_summary_json(browser_page, chain):
    tab, _ = browser_page
    store = ArtifactStore(chain)
    evaluate = store.latest("evaluate")
    summary = json.loads((store.path("evaluate", evaluate.fingerprint)
                          / "summary.json").read_text())
    checked = 0
    for name, keys in summary["experiments"].items():
        heads = tab.evaluate(f"Array.from(document.querySelectorAll('#exp-{name} th'))"
                             ".map(th => th.textContent)")
        rows = tab.evaluate(f"Array.from(document.querySelectorAll('#exp-{name} tbody tr'))"
                            ".map(tr => [tr.dataset.run, Array.from(tr.cells)"
                            ".map(td => td.textContent)])")
        assert sorted(r for r, _ in rows) == sorted(f"{k}|{kk}" for k in keys for kk in (6, 3))
        for run, cells in rows:
            for head, text in zip(heads, cells):
                assert text == fmt(summary["runs"][run][head]), (name, run, head)
                checked += 1
    assert checked > 100


def test_screenshot_is_written(browser_page, tmp_path):
    tab, _ = browser_page
    out = Path(os.environ.get("REPORT_SCREENSHOT_DIR") or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    shot = out / "report.png"
    tab.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 50_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"screenshot: {shot}")
