"""The layer contracts (pyproject.toml ``[tool.importlinter]``, docs/ARCHITECTURE.md "Layers")
hold for the checkout, and each of them breaks on the import it forbids.

``lint-imports`` reads every import statement of flows/, stages/ and storage/ (those inside
functions too) without running any of them; a contract that breaks names the import chain.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flows", "stages", "storage")

STAGES = "stages imports neither flows nor the artifact store"
STORAGE = "storage imports neither stages nor flows"
PRESENT = "only flows.present imports flows.present"
CYCLES = "no import cycles"


def _lint(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the project at ``root`` (its pyproject.toml, its packages first on the path)."""
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True, no_logo=True))"
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_layer_contracts_hold():
    r = _lint(ROOT)
    assert r.returncode == 0, f"a layer contract is broken (fix the import, not the contract):\n{r.stdout}{r.stderr}"
    for name in (STAGES, STORAGE, PRESENT, CYCLES):   # all of them checked, none dropped from pyproject.toml
        assert f"{name} KEPT" in r.stdout, r.stdout


def _copy(dst: Path) -> Path:
    """The packages' Python files and pyproject.toml, nothing else (no kernels, no caches)."""
    def ignore(folder, names):
        return [n for n in names if not (n.endswith(".py") or (Path(folder) / n).is_dir()) or n == "__pycache__"]

    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


# (file, the import appended to it, the contract it breaks)
FORBIDDEN = [
    ("stages/geometry.py", "from flows.runs import run_status", STAGES),
    ("stages/geometry.py", "from storage.store import ArtifactStore", STAGES),
    ("storage/formats.py", "import stages.geometry", STORAGE),
    ("storage/paths.py", "from flows.config import load_config", STORAGE),
    ("flows/runs.py", "from flows.present.report import write_report", PRESENT),
    ("flows/nodes/ingest.py", "import flows.present.export", PRESENT),
    ("flows/present/report.py", "from flows.present.cli import print_status", CYCLES),   # cli imports report
    ("flows/present/deployment.py", "from flows.present.server import use_prefect_api", CYCLES),
    ("flows/runs.py", "from flows.reconstruct import run_reconstruction", CYCLES),
]


@pytest.mark.parametrize("file, line, contract", FORBIDDEN, ids=[f"{f}:{c}" for f, _, c in FORBIDDEN])
def test_a_forbidden_import_breaks_its_contract(tmp_path, file, line, contract):
    root = _copy(tmp_path)
    with open(root / file, "a") as f:
        f.write(f"\n\ndef _layer_test():\n    {line}\n")      # inside a function: still an import
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"{contract} BROKEN" in r.stdout, r.stdout
