"""A non-editable install finds configs/, the presets and the benchmarks in the package.

The wheel is built from a copy of the checkout's files (setup.py's build_py copies configs/
and benchmarks/ into storage/_data), installed with ``pip install --no-deps --target``, and
run with that folder first on PYTHONPATH from outside the checkout, so nothing can come
from the source tree. Measured here: build 3 s, the whole test ~15 s on 2 shared cores.
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT
from storage import paths
from storage.errors import ReefMapError


def _setup_module():
    spec = importlib.util.spec_from_file_location("reefmap_setup", ROOT / "setup.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)   # __name__ != "__main__": setup() is not called
    return mod


def test_data_dir_prefers_the_wheels_copy(tmp_path, monkeypatch):
    (tmp_path / "configs").mkdir()
    monkeypatch.setattr(paths, "PACKAGE_DATA", tmp_path)
    assert paths.data_dir("configs") == tmp_path / "configs"
    assert paths.data_dir("benchmarks") == ROOT / "benchmarks"          # not shipped here: the checkout's
    monkeypatch.setattr(paths, "CHECKOUT", tmp_path / "nowhere")
    with pytest.raises(ReefMapError, match="benchmarks/ not found"):
        paths.data_dir("benchmarks")


def test_shipped_files_are_every_config_and_benchmark():
    shipped = {rel for _, rel in _setup_module().shipped_files()}
    configs = {f"configs/{p.relative_to(ROOT / 'configs').as_posix()}" for p in (ROOT / "configs").rglob("*.yaml")}
    assert configs <= shipped and {"configs/default.yaml", "configs/demo.yaml", "configs/survey-template.yaml",
                                   "configs/presets/demo.yaml", "configs/presets/tektite.yaml"} <= shipped
    assert {f"benchmarks/{p.name}" for p in (ROOT / "benchmarks").glob("*.py")} <= shipped
    assert "benchmarks/survey_factory.py" in shipped     # bench_pipeline's tiny survey


def _tracked_copy(dst: Path) -> Path:
    """The checkout's tracked and new (not ignored) files, without work folders."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for f in files:
        src = ROOT / f
        if f and src.is_file() and not f.startswith(("work/", "workdir/")):
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)
    return dst


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to copy the package's files from")
    tmp = tmp_path_factory.mktemp("wheel")
    src = _tracked_copy(tmp / "src")
    env = dict(os.environ, PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp / "whl"), str(src)], check=True, env=env, cwd=tmp)
    (wheel,) = (tmp / "whl").glob("reefmapgs-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    "--target", str(tmp / "site"), str(wheel)], check=True, env=env, cwd=tmp)
    return wheel, tmp / "site"


def test_wheel_holds_configs_presets_benchmarks_kernels(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for _, rel in _setup_module().shipped_files():
        assert f"storage/_data/{rel}" in names, rel
    kernels = {f"stages/render/csrc/{p.name}" for p in (ROOT / "stages" / "render" / "csrc").iterdir() if p.is_file()}
    assert kernels and kernels <= names
    assert not any(n.startswith(("configs/", "benchmarks/", "tests/")) for n in names)   # nothing top-level


_PRELUDE = r"""
import sys
from pathlib import Path
site = Path(sys.argv[1]).resolve()
import flows, storage.paths
assert Path(flows.__file__).resolve().is_relative_to(site), flows.__file__
import flows.present.cli as cli
from flows.config import CONFIG_DIR
from stages.simulate import available_presets, load_preset, simulate
"""

CHECK_PATHS = _PRELUDE + r"""
from flows.config import load_config
from stages.simulate.config import PRESET_DIR
assert CONFIG_DIR == site / "storage" / "_data" / "configs", CONFIG_DIR
assert PRESET_DIR.is_relative_to(site), PRESET_DIR
assert {"demo", "tektite", "yawzi"} <= set(available_presets()), available_presets()
load_config(CONFIG_DIR / "demo.yaml")
load_config(CONFIG_DIR / "default.yaml")
for name in available_presets():
    load_preset(name)
seen = {}
cli.cmd_run = lambda ns: seen.setdefault("config", ns.config) and 0
cli.cmd_simulate = lambda ns: seen.setdefault("preset", ns.preset) and 0
assert cli.main(["demo", "--workdir", "demo"]) == 0
assert Path(seen["config"]).resolve() == CONFIG_DIR / "demo.yaml" and seen["preset"] == "demo", seen
assert cli.main(["bench", "pipeline", "--help"]) == 0
bench = storage.paths.data_dir("benchmarks")
assert bench == site / "storage" / "_data" / "benchmarks", bench
sys.path.insert(0, str(bench))
from survey_factory import make_survey   # what bench_pipeline builds its survey with
from storage.survey import read_survey
assert len(read_survey(make_survey(Path("tiny"), frames=2)).frames) == 2
print("OK")
"""

CHECK_RUN = _PRELUDE + r"""
s = simulate(load_preset("demo", {"max_frames": 2}), Path("sim"), seed=0)   # the preset, end to end
assert s.frames == 2 and (Path("sim") / "survey.yaml").is_file()
for what in ("render", "simulate"):
    assert cli.main(["bench", what, "--help"]) == 0, what
print("OK")
"""


def _run_installed(site: Path, code: str, cwd: Path) -> str:
    env = dict(os.environ, PYTHONPATH=str(site), DO_NOT_TRACK="1")
    r = subprocess.run([sys.executable, "-c", code, str(site)], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def test_demo_bench_presets_paths_from_the_wheel(installed, tmp_path):
    out = _run_installed(installed[1], CHECK_PATHS, tmp_path)
    assert "usage: bench_pipeline.py" in out


@pytest.mark.slow
def test_preset_simulates_and_benches_start_from_the_wheel(installed, tmp_path):
    """~18 s (torch's import for bench render, a 2-frame demo simulation)."""
    out = _run_installed(installed[1], CHECK_RUN, tmp_path)
    assert "usage: reefmap bench render" in out and "usage: bench_simulate.py" in out
