"""Artifact store, formats and cache-key rules."""
from __future__ import annotations

import json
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
              "    import flows.config, flows.present.cli, storage.survey, storage.formats\n"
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


# -- resume after kill -9 / power loss (issue 13) ---------------------------------------------
HASHER = """
import sys, time
import json
from pathlib import Path
from storage.hashing import use_digest_cache, digest_path
cache = use_digest_cache(Path(sys.argv[1]), flush_every=int(sys.argv[3]), flush_every_s=3600.0)
files = sorted(Path(sys.argv[2]).iterdir())
for i, f in enumerate(files):
    digest_path(f)
    if i == len(files) // 2:
        Path(sys.argv[4]).write_text(str(i + 1))   # half the survey hashed: the parent kills us
        time.sleep(120)
"""


def test_file_digests_survive_a_kill_9_mid_hash(tmp_path, monkeypatch):
    """The digest table is saved while hashing, so the run after a kill -9 does not re-hash
    what was hashed before it (it was saved only at the end of a run)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT
    import storage.hashing as hashing

    survey = tmp_path / "images"
    survey.mkdir()
    for i in range(40):
        (survey / f"{i:04d}.raw").write_bytes(bytes([i]) * 4096)
    table, marker = tmp_path / "cache" / "file-digests.json", tmp_path / "half"
    proc = subprocess.Popen([sys.executable, "-c", HASHER, str(table), str(survey), "5", str(marker)],
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not marker.exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    hashed = int(marker.read_text())                   # 21 files hashed when it was killed
    saved = hashing.FileDigestCache(table)             # the table on disk is whole JSON
    assert hashed - 5 < len(saved) <= hashed           # at most flush_every - 1 digests lost
    assert not list(table.parent.glob("*.tmp*"))
    # the resumed run hashes only what the killed one had not saved
    calls = []
    real = hashing.sha256_file
    monkeypatch.setattr(hashing, "sha256_file", lambda p: calls.append(p) or real(p))
    resumed = hashing.FileDigestCache(table)
    for f in sorted(survey.iterdir()):
        resumed.digest(f)
    assert len(calls) == 40 - len(saved)


def test_flush_interval_changes_when_the_table_is_written_not_the_digests(tmp_path):
    from storage.hashing import FileDigestCache

    files = []
    for i in range(7):
        files.append(tmp_path / f"f{i}")
        files[-1].write_bytes(b"x" * i)
    a = FileDigestCache(tmp_path / "a.json", flush_every=1)
    b = FileDigestCache(tmp_path / "b.json", flush_every=1000, flush_every_s=0.0)   # time-driven
    c = FileDigestCache(tmp_path / "c.json", flush_every=1000, flush_every_s=1e9)   # only on save()
    da, db, dc = ([x.digest(f) for f in files] for x in (a, b, c))
    assert da == db == dc
    assert len(FileDigestCache(tmp_path / "a.json")) == 7 == len(FileDigestCache(tmp_path / "b.json"))
    assert not (tmp_path / "c.json").exists()
    c.save()
    assert len(FileDigestCache(tmp_path / "c.json")) == 7


def _published(tmp_path):
    st = ArtifactStore(tmp_path)
    with st.staging("s", "k") as d:
        (d / "a.bin").write_bytes(b"a" * 1000)
        (d / "sub").mkdir()
        (d / "sub" / "b.bin").write_bytes(b"b" * 10)
        m = st.publish(d, stage="s", key="k", inputs={}, config={}, code_version="1", figures={}, wall_s=0.0)
    return st, m


def _age(m, seconds=10):
    """Make the files look written well before the manifest (as they are, outside a test)."""
    import os

    for f in m.files:
        p = m.path(f.path)
        st = p.stat()
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns - int(seconds * 1e9)))
    mf = json.loads(m.path("manifest.json").read_text())
    for f in mf["files"]:
        f["mtime_ns"] = m.path(f["path"]).stat().st_mtime_ns
    m.path("manifest.json").write_text(json.dumps(mf))


def test_fast_verification_checks_size_and_mtime_and_rehashes_what_changed(tmp_path, monkeypatch):
    import os

    import storage.store as store_mod

    st, m = _published(tmp_path)
    assert all(f.mtime_ns for f in m.files)
    _age(m)
    calls = []
    real = store_mod._sha256
    monkeypatch.setattr(store_mod, "_sha256", lambda p, fsync=False: calls.append(p) or real(p, fsync))
    assert st.lookup("s", "k", verify="fast") is not None and calls == []      # no byte read
    assert st.lookup("s", "k", verify=True) is not None and calls == []        # true = fast
    assert st.lookup("s", "k", verify="full") is not None and len(calls) == 2  # every file re-hashed
    # a same-size rewrite that restores the mtime: only "full" sees it (documented)
    p = m.path("a.bin")
    t = p.stat().st_mtime_ns
    p.write_bytes(b"z" * 1000)
    os.utime(p, ns=(t, t))
    assert st.lookup("s", "k", verify="fast") is not None
    assert st.lookup("s", "k", verify="off") is not None
    assert st.lookup("s", "k", verify="full") is None                         # quarantined
    # a same-size rewrite with a new mtime: fast re-hashes that file and finds it
    st, m = _published(tmp_path / "2")
    _age(m)
    p = m.path("sub/b.bin")
    p.write_bytes(b"c" * 10)
    assert st.lookup("s", "k", verify="fast") is None


def test_fast_verification_rehashes_racily_clean_files(tmp_path):
    """A file whose recorded mtime is not older than the manifest could have been rewritten in
    the same timestamp tick (git's "racy clean"): fast re-hashes it."""
    import os

    st, m = _published(tmp_path)
    mf = m.path("manifest.json")
    p = m.path("a.bin")
    t = p.stat().st_mtime_ns
    os.utime(mf, ns=(t, t))                            # the manifest written in the same tick
    p.write_bytes(b"q" * 1000)                         # rewritten in that tick too
    os.utime(p, ns=(t, t))
    assert st.lookup("s", "k", verify="fast") is None


def test_verify_modes_and_old_manifests(tmp_path):
    from storage.errors import StoreError
    from storage.store import verify_mode

    assert [verify_mode(v) for v in (True, False, "full", "fast", "off")] == ["fast", "off", "full", "fast", "off"]
    with pytest.raises(StoreError, match="full, fast, off"):
        verify_mode("sometimes")
    from flows.config import load_config

    assert load_config(None, ["run.verify_artifacts=full"]).run.verify_artifacts == "full"
    # a manifest written before mtimes were recorded is verified in full, and still reads
    st, m = _published(tmp_path)
    mf = json.loads(m.path("manifest.json").read_text())
    for f in mf["files"]:
        del f["mtime_ns"]
    del mf["timings"]
    m.path("manifest.json").write_text(json.dumps(mf))
    m.path("a.bin").write_bytes(b"y" * 1000)
    assert st.lookup("s", "k", verify="fast") is None


def test_publish_fsyncs_the_files_the_manifest_and_the_renamed_folder(tmp_path, monkeypatch):
    import storage.store as store_mod

    synced_dirs, synced_files = [], []
    monkeypatch.setattr(store_mod, "fsync_dir", lambda p: synced_dirs.append(Path(p)))
    real = store_mod._sha256
    monkeypatch.setattr(store_mod, "_sha256", lambda p, fsync=False: (synced_files.append(p) if fsync else None)
                        or real(p, fsync))
    st, m = _published(tmp_path)
    assert {p.name for p in synced_files} == {"a.bin", "b.bin"}
    assert synced_dirs[-1] == m.path().parent           # after the rename: the folder that names it
    assert any(p.name == "sub" for p in synced_dirs)
