"""reefmap report (issue 14): the HTML page of a run, from disk, with no network.

Fast tests: a real run of the navigation stages (tests/test_export.py's ``build_workdir``:
attitude, ekf, graph, evaluate_trajectory on nav_synth's rosette; ingest and rectify
hand-made with the store API), once stopped after navigation (the ReefMapGS sections are
n/a with their reason) and once completed with small hand-made splat.ring / evaluate_render
/ monodepth artifacts journalled as the run's. A headless Chromium (Playwright driving the
system's chromium) opens the page and checks that every image loads and nothing errs.
The slow test runs `reefmap run` end to end on the tiny survey and checks that it wrote
the report itself.
"""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from storage import formats
from artifact_factory import publish_artifact
from browser import chromium
from test_export import build_workdir

ROOT = Path(__file__).resolve().parents[1]
SECTION_IDS = ("run", "trajectories", "uncertainty", "rings", "renders", "beta", "depth", "products", "walltimes",
               "warnings", "figures")


# -- helpers --------------------------------------------------------------------------------
def _publish(work: Path, ctx, stage: str, files: dict, figures: dict, item: str | None = None,
             timings: dict | None = None):
    return publish_artifact(work, stage, files, f"rep-{stage}-{item or 'all'}", figures, item, 1.5, timings, ctx)


def _sections(page: str) -> dict[str, str]:
    """section id -> its HTML."""
    return dict(re.findall(r'<section id="([^"]+)">(.*?)</section>', page, re.S))


def _check_page(index: Path) -> tuple[str, dict[str, str]]:
    """The page's invariants: every section, every <img> a file under the report, nothing remote."""
    page = index.read_text()
    secs = _sections(page)
    assert tuple(secs) == SECTION_IDS, list(secs)
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', page)
    assert srcs, "no image"
    for s in srcs:
        assert not s.startswith(("/", "file:", "data:")), s   # relative: the folder can be moved or copied
        assert (index.parent / s).is_file(), s
    assert not re.search(r"https?://", page), re.search(r".{60}https?://.{60}", page).group(0)
    assert "<script" not in page and "<link" not in page
    return page, secs


def _na(section_html: str) -> str | None:
    m = re.match(r'<h2>[^<]*</h2><p class="na">(.*?)</p>$', section_html, re.S)
    return m.group(1) if m else None


# -- fixtures --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def nav_only(tmp_path_factory):
    """A run stopped after navigation: no monodepth, rings, splat or evaluate_render."""
    from flows.present.report import write_report

    w = build_workdir(tmp_path_factory.mktemp("report-nav"), with_splat=False)
    return {**w, "index": write_report(w["work"])}


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The navigation run + splat + small ReefMapGS / monodepth artifacts, and some warnings."""
    from flows.present.report import write_report

    w = build_workdir(tmp_path_factory.mktemp("report-full"), with_splat=True)
    work, ctx = w["work"], w["ctx"]
    names = w["data"].frames["name"].astype(str).tolist()
    stems = [Path(n).stem for n in names]
    rng = np.random.default_rng(0)
    # the ReefMapGS loop: seed + two rings, the second re-solved; one frame rejected by tracking
    _publish(work, ctx, "splat.seed", {f"beta/ring000_{stems[0]}.png": rng.integers(0, 255, (12, 48, 3), dtype=np.uint8)},
             {"gaussians": 1000, "frames": 3, "beta_examples": [f"beta/ring000_{stems[0]}.png"]})
    for k, (g, resolved) in enumerate(((1500, False), (2100, True)), start=1):
        tracks = pd.DataFrame({"name": names[3 * k:3 * k + 2], "accepted": [True, False],
                               "reason": ["", "map covers 12 px < track_min_pixels 500"]})
        _publish(work, ctx, "splat.ring", {"tracks.parquet": tracks},
                 {"ring": k, "frames": 2, "refined": 1, "rejected": 1, "mean_correction_m": 0.01 * k,
                  "mean_correction_deg": 0.3 * k, "resolved": resolved, "gaussians": g}, item=f"ring-{k:03d}")
    # evaluate_render: three examples of ring 0 (two are shown), one of ring 1
    ex = {f"examples/ring{r:03d}_{stems[i]}.png": rng.integers(0, 255, (12, 48, 3), dtype=np.uint8)
          for r, i in ((0, 0), (0, 1), (0, 2), (1, 4))}
    frames = pd.DataFrame({"name": names[:6], "ring": [0, 0, 0, 1, 1, 2], "heldout": [False] * 5 + [True],
                           "psnr_db": [25.0, 26.0, 27.0, 24.0, 23.0, 21.0], "ssim": 0.8, "lpips": np.nan,
                           "coverage": 1.0})
    _publish(work, ctx, "evaluate_render", {**ex, "frames.parquet": frames},
             {"psnr_db": 25.0, "lpips": "n/a (no evaluate_render.lpips_weights folder)", "ssim": None})
    # monodepth: five frames with a depth map and a mask, one without ("no valid depth")
    files, rows = {}, []
    for i, s in enumerate(stems[:6]):
        ok = i != 2
        d = 1.8 + 0.1 * rng.random((9, 16))
        if ok:
            files[f"depth/{s}.exr"] = lambda p, d=d: formats.write_exr_depth(p, d.astype(np.float32))
            files[f"mask/{s}.png"] = np.full((9, 16), 255, np.uint8)
        rows.append({"name": names[i], "ok": ok, "reason": "" if ok else "no valid depth",
                     "depth": f"depth/{s}.exr" if ok else "", "mask": f"mask/{s}.png" if ok else ""})
    _publish(work, ctx, "monodepth", {**files, "frames.parquet": pd.DataFrame(rows)},
             {"frames_ok": 5, "depth_source": "random-init, trained on this survey"}, timings={"train_s": 12.5})
    # the reef products (a 40 x 60 grid of 5 cm, 1 m rugosity cells) and their evaluation
    _publish(work, ctx, "products", _products_files(rng), {"site_rugosity": 1.02})
    _publish(work, ctx, "evaluate_products", {}, {"dem_rmse_m": 0.0123, "dem_bias_m": -0.004,
                                                  "site_rugosity_rel_error": 0.01, "ortho_psnr_db": 21.5,
                                                  "rugosity_cell_rmse": "n/a (no rugosity cell)"})
    # a rejected tag sighting and a failed stage
    _publish(work, ctx, "landmark", {"frames.parquet": pd.DataFrame({
        "name": names[:3], "ok": True, "reason": "", "status": ["detected", "ambiguous", "not_found"],
        "detail": ["", "IPPE solutions differ by 23 deg", ""]})}, {"detections": 1, "frames_failed": 2, "rejected": {}})
    ctx.log_event(stage="evaluate_depth", event="failed", wall_s=0.1, error="StageError: boom in evaluate_depth")
    return {**w, "index": write_report(work), "names": names, "stems": stems}


def _products_files(rng) -> dict:
    """dem.tif, orthomosaic.tif, rugosity.tif, products.json as the products stage writes them."""
    import rasterio
    from rasterio.transform import Affine

    def tif(bands: np.ndarray, tf: tuple, dtype: str):
        def write(p):
            with rasterio.open(p, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1],
                               count=bands.shape[0], dtype=dtype, transform=Affine.from_gdal(*tf),
                               nodata=-9999.0 if dtype == "float32" else None) as ds:
                ds.write(bands.astype(dtype))
        return write

    tf = (-1.5, 0.05, 0.0, 1.0, 0.0, -0.05)
    dem = 0.1 * rng.random((1, 40, 60))
    dem[0, :4] = -9999.0
    return {"dem.tif": tif(dem, tf, "float32"),
            "orthomosaic.tif": tif(rng.integers(0, 255, (4, 40, 60)), tf, "uint8"),
            "rugosity.tif": tif(1 + 0.05 * rng.random((1, 2, 3)), (-1.5, 1.0, 0.0, 1.0, 0.0, -1.0), "float32"),
            "products.json": {"rugosity_cell_m": 1.0, "site_surface_area_ratio": 1.03, "utm_epsg": None}}


# -- the page -----------------------------------------------------------------------------------
def test_a_run_stopped_after_navigation_says_why_each_section_is_empty(nav_only):
    page, secs = _check_page(nav_only["index"])
    assert "trajectories.png" in secs["trajectories"] and "uncertainty.png" in secs["uncertainty"]
    for sid, stage in (("rings", "splat.ring"), ("renders", "evaluate_render"), ("depth", "monodepth"),
                       ("products", "products")):
        why = _na(secs[sid])
        assert why is not None and why.startswith("n/a (") and stage in why, (sid, secs[sid][:300])
        assert "has no" in why or "not run" in why, why
    assert _na(secs["beta"]).startswith("n/a (no β in this run")
    # the trajectories it has and says which it lacks
    t = secs["trajectories"]
    for label in ("reference", "truth (simulated)", "EKF dead reckoning", "GTSAM pose graph", "the world origin (the graph is anchored on it)"):
        assert label in t, label
    assert "ReefMapGS" not in t.split("</table>")[0] and "splat.tum" in t
    run_id = nav_only["ctx"].run_id
    assert run_id in secs["run"]


def test_trajectories_are_aligned_onto_the_graph_and_the_tag_is_the_origin(nav_only):
    t = _sections(nav_only["index"].read_text())["trajectories"]
    n = len(nav_only["data"].frames)
    assert f"SE(3)-aligned onto the graph trajectory over {n} common frames" in t
    assert "as estimated (world = tag frame)" in t


def test_umeyama_recovers_a_rigid_motion():
    from flows.present.report import umeyama_se3
    from stages.geometry import se3_exp

    rng = np.random.default_rng(4)
    src = rng.normal(0, 2.0, (30, 3))
    T = se3_exp(np.array([0.3, -0.2, 1.1, 0.5, -2.0, 0.25]))
    R, t = umeyama_se3(src, src @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-12)
    # a reflection is never returned (Umeyama's S matrix)
    R2, _ = umeyama_se3(src, src * [1, 1, -1])
    assert np.linalg.det(R2) > 0


def test_a_complete_run_shows_rings_renders_depth_and_every_warning(full):
    page, secs = _check_page(full["index"])
    for sid in ("trajectories", "uncertainty", "rings", "renders", "beta", "depth"):
        assert _na(secs[sid]) is None, (sid, secs[sid][:400])
    assert f'src="img/beta/ring000_{full["stems"][0]}.png"' in secs["beta"]
    assert "ReefMapGS" in secs["trajectories"]
    # renders: at most two per ring, copied beside the page, captioned with the frame's PSNR
    shown = re.findall(r'src="img/renders/(ring\d+)_[^"]+\.png"', secs["renders"])
    assert sorted(shown) == ["ring000", "ring000", "ring001"]
    assert "PSNR 25.0 dB" in secs["renders"] and f"frame {full['stems'][0]}" in secs["renders"]
    # the per-ring table: both rings, the re-solve
    assert secs["rings"].count("<tr>") == 3 and "True" in secs["rings"]
    assert "random-init, trained on this survey" in secs["depth"]
    p = secs["products"]
    assert _na(p) is None and 'src="img/products.png"' in p, p[:400]
    assert "0.0123" in p and "n/a (no rugosity cell)" in p and "60 x 40 cells of 50.0 mm" in p
    w = secs["warnings"]
    assert "StageError: boom in evaluate_depth" in w
    assert "no valid depth" in w and full["names"][2] in w                      # bad frame
    assert "IPPE solutions differ by 23 deg" in w and "ambiguous" in w         # rejected tag detection
    assert "map covers 12 px &lt; track_min_pixels 500" in w                  # tracking rejection
    assert "n/a (no evaluate_render.lpips_weights folder)" in w and "ssim" in w  # n/a metrics
    assert re.search(r"<td>landmark</td><td>frames_failed</td><td class=\"num\">2</td>", w)  # counts of drops
    # wall times: this run's and the artifact's, and the phases
    wt = secs["walltimes"]
    assert "train_s=12.5" in wt and "monodepth" in wt
    assert re.search(r"<td>splat\.ring</td><td>done</td><td class=\"num\">3\.0</td><td class=\"num\">3\.0</td>", wt)
    assert 'src="img/walltimes.png"' in wt and (full["index"].parent / "img" / "walltimes.png").stat().st_size > 1000
    # the figures table of every stage
    f = secs["figures"]
    for stage in ("ingest", "graph", "evaluate_trajectory", "splat", "monodepth", "evaluate_render"):
        assert f"<summary>{stage}: " in f, stage
    assert "graph.ate_m" in f


def test_rewriting_replaces_the_previous_report(full, tmp_path):
    from flows.present.report import write_report

    index = full["index"]
    stale = index.parent / "img" / "stale.png"
    stale.write_bytes(b"x")
    again = write_report(full["work"])
    assert again == index and index.is_file() and not stale.exists()
    assert not list(index.parent.parent.glob(".report.*"))


def test_a_section_that_cannot_be_drawn_says_so_and_the_page_is_still_written(nav_only, monkeypatch):
    from flows.present import report

    def broken(ctx):
        raise ValueError("unreadable table x.parquet")

    broken.title = "Broken"
    monkeypatch.setattr(report, "SECTIONS", (report._overview, broken, report._warnings))
    page = report.write_report(nav_only["work"]).read_text()
    assert "n/a (this section could not be drawn: ValueError: unreadable table x.parquet)" in page
    assert '<section id="warnings">' in page


def test_errors_name_the_workdir_and_the_run(tmp_path, nav_only):
    from flows.present.report import ReportError, write_report

    with pytest.raises(ReportError, match=r"no run in workdir .*run `reefmap run` first"):
        write_report(tmp_path / "empty")
    with pytest.raises(ReportError, match=r"run 'nope' is not in .*runs there: " + nav_only["ctx"].run_id):
        write_report(nav_only["work"], "nope")


# -- the command line ---------------------------------------------------------------------------
def test_cli_report_writes_the_page(nav_only, capsys):
    from flows.present.cli import main

    assert main(["report", "--workdir", str(nav_only["work"]), "--run", nav_only["ctx"].run_id]) == 0
    assert "index.html" in capsys.readouterr().out
    assert main(["report", "--workdir", str(nav_only["work"] / "nothing")]) == 2


def _run_args(tmp_path: Path, work: Path):
    import argparse

    from survey_factory import make_survey

    survey = make_survey(tmp_path / "survey")
    return argparse.Namespace(survey=str(survey), workdir=str(work), config=None, set=[])


def test_reefmap_run_writes_the_report_also_when_a_stage_failed(nav_only, tmp_path, monkeypatch):
    from flows import reconstruct
    from flows.present import cli

    work = nav_only["work"]
    shutil.rmtree(work / "report", ignore_errors=True)
    summary = {"run_id": nav_only["ctx"].run_id, "state": "failed", "stages": {}, "events": "x"}
    monkeypatch.setattr(reconstruct, "run_reconstruction", lambda *a, **k: summary)
    assert cli.cmd_run(_run_args(tmp_path, work)) == cli.EXIT_FAILED
    assert (work / "report" / "index.html").is_file()


def test_a_report_failure_does_not_change_the_runs_exit_code(nav_only, tmp_path, monkeypatch, caplog):
    from flows import reconstruct
    from flows.present import cli, report

    summary = {"run_id": nav_only["ctx"].run_id, "state": "done", "stages": {}}
    monkeypatch.setattr(reconstruct, "run_reconstruction", lambda *a, **k: summary)

    def fail(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(report, "write_report", fail)
    with caplog.at_level(logging.WARNING, logger="flows.present.report"):
        assert cli.cmd_run(_run_args(tmp_path, nav_only["work"])) == cli.EXIT_OK
    assert any("report: not written (OSError: disk full)" in r.getMessage() for r in caplog.records)


# -- a real browser -------------------------------------------------------------------------------


def browser_check(index: Path) -> dict:
    """Open the page in headless Chromium: each image's naturalWidth, console errors, page errors."""
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium executable on PATH (Debian: apt-get install chromium); "
                    "`playwright install` is not used (it downloads a browser)")
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
            page.goto(index.resolve().as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, "
                                   "i.naturalWidth])")
            title = page.title()
        finally:
            browser.close()
    return {"images": images, "errors": errors, "title": title}


def test_the_page_renders_in_a_browser(full):
    r = browser_check(full["index"])
    assert r["title"].startswith("ReefMapGS report: run ")
    assert len(r["images"]) >= 6
    bad = [src for src, complete, w in r["images"] if not complete or w <= 0]
    assert not bad, bad
    assert not r["errors"], r["errors"]


def test_the_browser_check_sees_a_broken_image(full, tmp_path):
    """The check can fail: a page whose image file is gone reports it."""
    copy = tmp_path / "report"
    shutil.copytree(full["index"].parent, copy)
    (copy / "img" / "trajectories.png").unlink()
    r = browser_check(copy / "index.html")
    broken = [src for src, complete, w in r["images"] if w <= 0]
    assert broken == ["img/trajectories.png"], r["images"]


# -- end to end ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_reefmap_run_end_to_end_writes_a_complete_report(tmp_path):
    from survey_factory import make_survey
    from test_splat_flow import SETS

    survey = make_survey(tmp_path / "survey", frames=8, seconds=4.0)
    work = tmp_path / "work"
    args = [sys.executable, "-m", "flows.present.cli", "run", "--survey", str(survey), "--workdir", str(work)]
    for s in SETS:
        args += ["--set", s]
    r = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, PREFECT_HOME=""),
                       timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "report: " in r.stderr
    index = work / "report" / "index.html"
    page, secs = _check_page(index)
    for sid in ("trajectories", "rings", "renders", "depth"):
        assert _na(secs[sid]) is None, (sid, secs[sid][:400])
    # the tiny survey's random frames show no tag: the graph is unanchored (graph.on_no_tag=odometry)
    assert "the graph is not anchored on the tag" in _na(secs["uncertainty"])
    st = json.loads(subprocess.run([sys.executable, "-m", "flows.present.cli", "status", "--workdir", str(work), "--json"],
                                   capture_output=True, text=True, cwd=ROOT).stdout)
    assert st["run_id"] in secs["run"]
    b = browser_check(index)
    assert all(w > 0 for _, _, w in b["images"]) and not b["errors"], b
