"""Start-up cost of the command line: `import pipelines.cli` and `pipelines --help` import
neither torch nor Dask, and the data stages with one worker (run in this process) import no
torch and start no cluster (checked in fresh interpreters through `sys.modules`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from womd_curation.synthetic import SyntheticConfig, generate_shards

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "dask", "distributed")


def _modules_after(code: str) -> dict:
    """Run `code` in a fresh interpreter; the heavy modules it imported, and its result."""
    script = (f"import json, sys\n{code}\n"
              f"print(json.dumps({{'heavy': sorted(m for m in {HEAVY!r} if m in sys.modules), "
              f"'result': globals().get('result')}}))")
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


def test_importing_the_cli_imports_no_torch_nor_dask():
    assert _modules_after("import pipelines.cli")["heavy"] == []


def test_help_imports_no_torch_nor_dask():
    out = _modules_after(
        "from pipelines.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    result = e.code\n")
    assert out == {"heavy": [], "result": 0}


def test_data_stages_on_one_worker_import_no_torch_and_start_no_cluster(tmp_path):
    generate_shards(tmp_path / "in" / "training",
                    SyntheticConfig(num_scenarios=12, num_shards=2, seed=3))
    art = tmp_path / "art"
    out = _modules_after(
        "import contextlib, io\n"
        "from pipelines.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        f"    result = [main(['run', stage, '--input', {str(tmp_path / 'in')!r}, '--artifacts', "
        f"{str(art)!r}, '--workers', '1', '--no-progress']) for stage in ('curate', 'features')]\n")
    assert out == {"heavy": [], "result": [0, 0]}
    assert len(list(art.glob("features/*/manifest.json"))) == 1


def test_a_single_shard_starts_no_cluster_whatever_the_workers(tmp_path):
    generate_shards(tmp_path / "in" / "training",
                    SyntheticConfig(num_scenarios=6, num_shards=1, seed=4))
    out = _modules_after(
        "import contextlib, io\n"
        "from pipelines.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        f"    result = main(['run', 'curate', '--input', {str(tmp_path / 'in')!r}, "
        f"'--artifacts', {str(tmp_path / 'art')!r}, '--workers', '2', '--no-progress'])\n")
    assert out == {"heavy": [], "result": 0}


def test_the_command_freezes_its_objects_before_the_interpreter_exits(tmp_path):
    """`pipelines` (the console script and `python -m pipelines`) is `pipelines.command.entry`:
    main(), then
    gc.freeze(), so the interpreter's exit does not walk every object the imports made;
    atexit handlers still run (they print here), and main() itself freezes nothing."""
    code = ("import atexit, gc, sys\n"
            "atexit.register(lambda: print('frozen at exit:', gc.get_freeze_count() > 0))\n"
            "from pipelines.cli import main\nfrom pipelines.command import entry\n"
            f"assert main(['ls', '--artifacts', {str(tmp_path)!r}]) == 0\n"
            "assert gc.get_freeze_count() == 0\n"
            f"sys.argv = ['pipelines', 'ls', '--artifacts', {str(tmp_path)!r}]\n"
            "sys.exit(entry())\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "frozen at exit: True"
    scripts = (REPO / "pyproject.toml").read_text()
    assert 'pipelines = "pipelines.command:entry"' in scripts
    assert "entry()" in (REPO / "pipelines" / "__main__.py").read_text()
