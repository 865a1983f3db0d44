"""`latent` is a library on plain arrays: it imports no other package of the project."""

from __future__ import annotations

import subprocess
import sys

MODULES = ["latent", "latent.codec", "latent.torch_codec", "latent.fit", "latent.analysis", "latent.figures",
           "latent.synthetic"]


def test_latent_imports_no_higher_package():
    code = (
        "import importlib, sys\n"
        f"for m in {MODULES!r}: importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('womd_curation', 'features', 'models', 'pipelines'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_plain_import_is_light():
    code = "import sys, latent; print('torch' in sys.modules, 'matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
