"""Artifact store, formats and cache-key rules."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flows.stage import cache_key, input_digest
from storage import formats
from storage.hashing import canonical_json, digest_path
from storage.store import ArtifactStore


def test_publish_is_atomic_and_verified(tmp_path):
    st = ArtifactStore(tmp_path)
    with st.staging("s", "k1") as d:
        (d / "x.bin").write_bytes(b"abc")
        (d / "sub").mkdir()
        (d / "sub" / "y.txt").write_text("y")
        assert st.lookup("s", "k1") is None                # nothing visible before publish
        m = st.publish(d, stage="s", key="k1", inputs={}, config={}, code_version="1", figures={"n": np.int64(3)}, wall_s=0.1)
    assert {f.path for f in m.files} == {"x.bin", "sub/y.txt"}
    assert m.figures == {"n": 3}
    assert st.lookup("s", "k1").digest == m.digest
    (tmp_path / "artifacts" / "s" / "k1" / "x.bin").write_bytes(b"abd")  # same size, other bytes
    assert st.lookup("s", "k1") is None


def test_failed_stage_leaves_nothing(tmp_path):
    st = ArtifactStore(tmp_path)
    with pytest.raises(ValueError):
        with st.staging("s", "k") as d:
            (d / "x").write_text("half")
            raise ValueError("boom")
    assert not list(st.tmp.iterdir()) and st.lookup("s", "k") is None


def test_paths_hash_by_content_not_name(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("same")
    b.write_text("same")
    assert input_digest(a) == input_digest(b)
    b.write_text("other")
    assert input_digest(a) != input_digest(b)
    with pytest.raises(TypeError, match="Path"):
        canonical_json({"p": a})
    k1 = cache_key("s", "1", "code", {"x": 1}, {"f": a})[0]
    assert k1 != cache_key("s", "1", "code", {"x": 2}, {"f": a})[0]
    assert k1 != cache_key("s", "2", "code", {"x": 1}, {"f": a})[0]
    assert digest_path(tmp_path).startswith("tree:")


def test_formats_round_trip(tmp_path):
    df = pd.DataFrame({"stamp_s": [0.0, 0.1], "v": [1, 2], "cov": [[1.0, 2.0], [3.0, 4.0]]})
    formats.write_table(tmp_path / "t.parquet", df)
    back = formats.read_table(tmp_path / "t.parquet")
    assert back["v"].tolist() == [1, 2] and list(back["cov"][1]) == [3.0, 4.0]
    d = np.random.default_rng(0).random((7, 9)).astype(np.float32)
    formats.write_exr_depth(tmp_path / "d.exr", d)
    np.testing.assert_array_equal(formats.read_exr(tmp_path / "d.exr"), d)
    rgb = np.random.default_rng(1).random((5, 4, 3)).astype(np.float32)
    formats.write_exr_rgb(tmp_path / "c.exr", rgb)
    np.testing.assert_allclose(formats.read_exr(tmp_path / "c.exr"), rgb, rtol=1e-3)
    img = np.random.default_rng(2).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    formats.write_png(tmp_path / "i.png", img)
    np.testing.assert_array_equal(formats.read_png(tmp_path / "i.png"), img)
    formats.write_ply(tmp_path / "p.ply", {"x": np.arange(3.0), "y": np.ones(3)})
    np.testing.assert_array_equal(formats.read_ply(tmp_path / "p.ply")["x"], [0, 1, 2])
    formats.write_json(tmp_path / "j.json", {"a": np.float32(1.5)})
    assert formats.read_json(tmp_path / "j.json") == {"a": 1.5}
    from storage.errors import StoreError

    (tmp_path / "bad.exr").write_bytes(b"nope")
    with pytest.raises(StoreError, match="bad.exr"):
        formats.read_exr(tmp_path / "bad.exr")


def test_code_fingerprint_ignores_import_history():
    """Importing unrelated project modules must not change a stage's fingerprint."""
    import subprocess
    import sys

    script = ("import sys\n"
              "if sys.argv[1] == 'more':\n"
              "    import flows.config, flows.cli, storage.survey, storage.formats\n"
              "from storage.hashing import code_fingerprint\n"
              "import toyflow\n"
              "print(code_fingerprint(toyflow.stage_a.fn))\n")
    from conftest import ROOT

    outs = [subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, cwd=ROOT / "tests",
                           env={**__import__("os").environ, "PYTHONPATH": f"{ROOT / 'tests'}:{ROOT}"}).stdout
            for mode in ("less", "more")]
    assert outs[0] and outs[0] == outs[1]


def test_fingerprint_covers_algorithms_not_machinery():
    import sys as _sys

    import toyflow  # noqa: F401
    from storage.hashing import _module_closure, PROJECT_PACKAGES

    import flows.nodes.ingest  # noqa: F401

    closure = _module_closure("flows.nodes.ingest", tuple(sorted(PROJECT_PACKAGES)))
    assert "stages.ingest" in closure and "storage.survey" in closure and "storage.formats" in closure
    assert not {"flows.stage", "flows._prefect", "storage.store"} & set(closure)
