"""The render benchmark's rows: the fields the issue asks for, computed in one run."""
import json

import pytest

from benchmarks import bench_render


def test_benchmark_rows_have_the_documented_fields_and_a_measured_speedup(monkeypatch):
    pytest.importorskip("torch")
    from stages.render.cpu import load_extension

    try:
        load_extension()
        backends = ("reference", "cpu")
    except Exception:  # no compiler: the reference row alone
        backends = ("reference",)
    monkeypatch.setattr(bench_render, "REFERENCE_BIG_GAUSSIANS", 100)  # exercise the cap
    rows = bench_render.run_benchmark([(64, 48, 400)], backends, repeats=4,
                                      subprocess_per_case=False)
    assert [r["backend"] for r in rows] == list(backends)
    for r in rows:
        for key in ("backend", "width", "height", "gaussians", "forward_ms",
                    "forward_backward_ms", "speedup_vs_reference", "peak_mb"):
            assert key in r, key
        assert (r["width"], r["height"], r["gaussians"]) == (64, 48, 400)
        assert r["forward_backward_ms"] > 0 and r["forward_ms"] > 0
        assert r["forward_backward_ms"] >= 0.5 * r["forward_ms"]
    ref = rows[0]
    assert ref["repeats"] == bench_render.REFERENCE_BIG_REPEATS and ref["speedup_vs_reference"] == 1.0
    for r in rows[1:]:
        assert r["repeats"] == 4
        assert r["speedup_vs_reference"] == pytest.approx(
            ref["forward_backward_ms"] / r["forward_backward_ms"], rel=0.06)
    json.dumps(rows)  # --json prints these
    table = bench_render.format_table(rows)
    assert table.count("\n") == 1 + len(rows) and "speedup_vs_reference" in table
