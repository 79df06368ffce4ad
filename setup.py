"""Build hook (all other metadata is in pyproject.toml).

The top-level ``configs/`` and ``benchmarks/`` stay where the product card puts them (the
source of truth, read in place from a checkout or an editable install). A wheel has no
top-level folders for them, so ``build_py`` copies them into the package as
``storage/_data/configs`` and ``storage/_data/benchmarks`` (with ``tests/survey_factory.py``,
which ``bench_pipeline`` uses), where ``storage.paths.data_dir`` finds them in a
non-editable install. Copies, not symlinks: a wheel keeps no links.
"""
from __future__ import annotations

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py as _build_py

ROOT = Path(__file__).resolve().parent
# folder in the package -> files copied there (globs relative to the checkout root)
SHIPPED = {
    "configs": ("configs/*.yaml", "configs/presets/*.yaml"),
    "benchmarks": ("benchmarks/*.py", "tests/survey_factory.py"),
}


def shipped_files(root: Path = ROOT) -> list[tuple[Path, str]]:
    """(source file, path inside storage/_data) for every file the wheel ships as data."""
    out = []
    for folder, globs in SHIPPED.items():
        for g in globs:
            out += [(p, f"{folder}/{p.relative_to(root / g.split('/')[0]).as_posix()}")
                    for p in sorted(root.glob(g)) if p.is_file()]
    return out


class build_py(_build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return   # an editable install reads the checkout's folders in place
        for src, rel in shipped_files():
            dst = Path(self.build_lib) / "storage" / "_data" / rel
            self.mkpath(str(dst.parent))
            self.copy_file(str(src), str(dst))


if __name__ == "__main__":   # setuptools' build backend runs this file as __main__; tests import it
    setup(cmdclass={"build_py": build_py})
