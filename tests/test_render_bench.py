"""The render benchmark: its rows and speed-ups computed right (fake timings, exact values), and
the claim it exists for, measured: the cpu backend beats the reference by a wide margin."""
import json

import pytest

from benchmarks import bench_render

ROW_FIELDS = ("backend", "width", "height", "gaussians", "forward_ms", "forward_backward_ms",
              "speedup_vs_reference", "peak_mb", "repeats")


def _fake_time_case(ms: dict):
    """A time_case that returns fixed timings per (backend, gaussians) and records its calls."""
    calls = []

    def time_case(backend, width, height, n, repeats):
        calls.append((backend, n, repeats))
        f, fb = ms[(backend, n)]
        return {"backend": backend, "width": width, "height": height, "gaussians": n, "forward_ms": f,
                "forward_backward_ms": fb, "peak_mb": 1.0, "threads": 1}

    return time_case, calls


def test_rows_and_speedups_from_fake_timings(monkeypatch):
    ms = {("reference", 400): (40.0, 120.0), ("cpu", 400): (1.0, 8.0),
          ("reference", 900): (90.0, 300.0), ("cpu", 900): (2.0, 40.0)}
    time_case, calls = _fake_time_case(ms)
    monkeypatch.setattr(bench_render, "time_case", time_case)
    monkeypatch.setattr(bench_render, "REFERENCE_BIG_GAUSSIANS", 500)   # the 900 case caps the reference
    rows = bench_render.run_benchmark([(64, 48, 400), (64, 48, 900)], ("reference", "cpu"), repeats=5,
                                      subprocess_per_case=False)
    assert calls == [("reference", 400, 5), ("cpu", 400, 5),
                     ("reference", 900, bench_render.REFERENCE_BIG_REPEATS), ("cpu", 900, 5)]
    assert [(r["backend"], r["gaussians"], r["speedup_vs_reference"], r["repeats"]) for r in rows] == [
        ("reference", 400, 1.0, 5), ("cpu", 400, 15.0, 5),
        ("reference", 900, 1.0, bench_render.REFERENCE_BIG_REPEATS), ("cpu", 900, 7.5, 5)]
    for r in rows:
        assert all(k in r for k in ROW_FIELDS), r
    json.dumps(rows)  # --json prints these
    table = bench_render.format_table(rows)
    assert table.count("\n") == 1 + len(rows) and "speedup_vs_reference" in table
    assert table.splitlines()[3].split(" | ")[:7] == ["cpu", "64", "48", "400", "1.0", "8.0", "15.0"]
    # without the reference there is no speed-up, and the row says why
    rows = bench_render.run_benchmark([(64, 48, 400)], ("cpu",), repeats=2, subprocess_per_case=False)
    assert rows[0]["speedup_vs_reference"] is None and "n/a" in rows[0]["note"]
    assert "n/a" in bench_render.format_table(rows)


def test_cpu_backend_is_faster_than_the_reference():
    """Measured, one small case (≈ 3 s): 64x48, 400 Gaussians. Here the C++ kernel ran ~80x
    faster than the PyTorch reference (forward + backward, one thread each); 5x leaves room for a
    loaded machine and still fails if the cpu backend fell back to the reference's speed."""
    torch = pytest.importorskip("torch")
    from stages.render.cpu import load_extension

    load_extension()   # a missing compiler is an error here: the cpu backend is the product's
    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # one thread each: a busy machine cannot stall an OpenMP barrier
    try:
        ref, cpu = bench_render.run_benchmark([(64, 48, 400)], ("reference", "cpu"), repeats=3,
                                              subprocess_per_case=False)
    finally:
        torch.set_num_threads(threads)
    assert (ref["backend"], cpu["backend"]) == ("reference", "cpu")
    assert cpu["forward_backward_ms"] > 0 and ref["forward_backward_ms"] > 0
    assert cpu["forward_backward_ms"] * 5 < ref["forward_backward_ms"], (ref, cpu)
    assert cpu["forward_ms"] * 5 < ref["forward_ms"], (ref, cpu)
    assert cpu["speedup_vs_reference"] == round(ref["forward_backward_ms"] / cpu["forward_backward_ms"], 1)
