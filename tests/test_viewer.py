"""reefmap view (issue 36, item 4): what the viewer reads from a run's artifacts (the capped
Gaussians, the graph and loop trajectories, the tag, the products' ground layer), its errors, and
the real thing: the viser server opened in the system Chromium, whose screenshot must show the
trajectories, the map and the ground layer in their colours.

The workdir is hand-made with the store API (tests/artifact_factory.py) and journalled as a run:
ingest (survey.json), graph (trajectory.parquet), splat (map.npz, trajectory.parquet) and products
(orthomosaic.tif, dem.tif written by rasterio on the products stage's grid convention).
"""
from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from artifact_factory import publish_artifact
from browser import chromium
from nav_synth import survey_json
from stages.geometry import matrix_to_quat_wxyz

N_GAUSS = 3000
SPLAT_RGB = np.array([255, 0, 160])      # magenta: the map's one colour
ORTHO_RGB = np.array([120, 0, 220])      # purple: the orthomosaic's
GROUND_Z = -0.10                         # the DEM's height where it is valid
GRID = (-2.0, -1.5, 2.0, 1.5)            # orthomosaic bounds x0, y0, x1, y1 [m]
GSD = 0.02


def _circle_poses(n: int, radius: float, z: float, phase: float = 0.0) -> pd.DataFrame:
    """Cameras on a circle looking straight down (camera z = world -z, x along world x)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    R = np.diag([1.0, -1.0, -1.0])
    q = matrix_to_quat_wxyz(np.repeat(R[None], n, axis=0))
    return pd.DataFrame({"stamp_s": np.arange(n, dtype=float), "name": [f"f{i:03d}" for i in range(n)],
                         "x": radius * np.cos(a), "y": radius * np.sin(a), "z": np.full(n, z),
                         "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]})


def _write_rasters(folder: Path) -> None:
    import rasterio
    from rasterio.transform import from_origin

    x0, y0, x1, y1 = GRID
    w, h = round((x1 - x0) / GSD), round((y1 - y0) / GSD)
    prof = dict(driver="GTiff", width=w, height=h, transform=from_origin(x0, y1, GSD, GSD))
    rgba = np.zeros((4, h, w), np.uint8)
    rgba[:3] = ORTHO_RGB[:, None, None]
    rgba[3] = 255
    rgba[:, : h // 10, : w // 10] = np.array([255, 255, 255, 255])[:, None, None]   # a white north-west corner
    with rasterio.open(folder / "orthomosaic.tif", "w", count=4, dtype="uint8", **prof) as dst:
        dst.write(rgba)
    dem = np.full((h, w), GROUND_Z, np.float32)
    dem[:, -w // 4:] = -9999.0          # nodata: must not move the median
    dem[: h // 4, : w // 4] = 5.0       # a few outliers above it (fewer than half)
    with rasterio.open(folder / "dem.tif", "w", count=1, dtype="float32", nodata=-9999.0, **prof) as dst:
        dst.write(dem, 1)


def _map_arrays(rng) -> dict[str, np.ndarray]:
    """N_GAUSS Gaussians on the plane z = 0 over [-1, 1]², opaque, in SPLAT_RGB; the first 10 faint."""
    means = np.column_stack([rng.uniform(-1, 1, (N_GAUSS, 2)), np.zeros(N_GAUSS)])
    op = np.full((N_GAUSS, 1), 4.0)
    op[:10] = -6.0                       # sigmoid -> 0.0025: the first to go under a cap
    sh = np.repeat(((SPLAT_RGB / 255.0 - 0.5) / 0.28209479177387814)[None], N_GAUSS, axis=0)
    return {"means": means, "log_scales": np.full((N_GAUSS, 1), np.log(0.03)), "opacity_logits": op, "sh_dc": sh}


def build_workdir(tmp: Path, with_splat: bool = True, with_products: bool = True) -> Path:
    from flows.runs import new_run

    work = tmp / "work"
    stages = ["ingest", "graph"] + (["splat"] if with_splat else []) + (["products"] if with_products else [])
    ctx = new_run(work, "{}", stages, ["test"])
    publish_artifact(work, "ingest", {"survey.json": survey_json()}, "test-ingest", ctx=ctx)
    publish_artifact(work, "graph", {"trajectory.parquet": _circle_poses(40, 1.2, 1.5)}, "test-graph", ctx=ctx)
    if with_splat:
        arrays = _map_arrays(np.random.default_rng(0))
        npz = {f"param/{k}": v.astype(np.float32) for k, v in arrays.items()}
        publish_artifact(work, "splat", {"map.npz": lambda p: np.savez(p, **npz),
                                         "trajectory.parquet": _circle_poses(40, 1.3, 1.6, 0.05)},
                         "test-splat", ctx=ctx)
    if with_products:
        publish_artifact(work, "products", {"orthomosaic.tif": lambda p: _write_rasters(p.parent)},   # + dem.tif
                         "test-products", ctx=ctx)
    return work


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return build_workdir(tmp_path_factory.mktemp("viewer"))


# -- what it reads ---------------------------------------------------------------------------------
def test_select_gaussians_keeps_the_most_opaque_and_largest():
    from flows.present.viewer import select_gaussians

    op = np.array([0.9, 0.1, 0.9, np.nan, 0.5])
    ls = np.log([0.1, 1.0, 0.01, 1.0, 0.1])
    # scores 0.009, 0.1, 0.00009, nan, 0.005
    assert select_gaussians(op, ls, 2).tolist() == [0, 1]
    assert select_gaussians(op, ls, 10).tolist() == [0, 1, 2, 4]   # the NaN one never


def test_scene_from_the_artifacts(workdir):
    from flows.present.viewer import load_scene

    s = load_scene(workdir, max_gaussians=N_GAUSS - 10)
    g = s.splats
    assert g.total == N_GAUSS and len(g.centers) == N_GAUSS - 10
    assert g.opacities.min() > 0.9                      # the 10 faint ones were left out
    np.testing.assert_allclose(g.covariances[0], 0.03 ** 2 * np.eye(3), rtol=1e-3)
    np.testing.assert_allclose(g.rgbs * 255, np.broadcast_to(SPLAT_RGB, g.rgbs.shape), atol=1.0)
    assert set(s.trajectories) == {"graph", "loop"}
    np.testing.assert_allclose(np.linalg.norm(s.trajectories["graph"][:, :2, 3], axis=1), 1.2)
    np.testing.assert_allclose(s.trajectories["loop"][:, 2, 3], 1.6)
    assert s.tag_size_m == pytest.approx(0.3)
    assert s.fov_aspect == pytest.approx((2 * np.arctan(240 / 500), 640 / 480))
    assert s.ground is not None
    assert s.ground.bounds == pytest.approx(GRID)
    assert s.ground.z == pytest.approx(GROUND_Z)         # nodata ignored, outliers a minority
    assert s.ground.rgba.shape == (150, 200, 4)
    assert s.ground.rgba[0, 0].tolist() == [255, 255, 255, 255]           # row 0 = north, col 0 = west
    assert s.ground.rgba[-1, -1, :3].tolist() == ORTHO_RGB.tolist()


def test_ground_layer_is_read_through_the_overviews_at_most_max_px(workdir):
    from flows.present.export import run_artifacts
    from flows.present.viewer import read_ground

    g = read_ground(run_artifacts(workdir).get("products"), max_px=50)
    assert g.rgba.shape == (38, 50, 4) and g.bounds == pytest.approx(GRID)


def test_without_products_no_ground_layer_and_a_ply_map_reads_too(tmp_path):
    from flows.present.viewer import load_scene, read_splats
    from stages.splat.ply import to_ply_fields
    from storage import formats

    w = build_workdir(tmp_path, with_products=False)
    s = load_scene(w)
    assert s.ground is None and any("no ground layer" in n for n in s.notes)
    m = publish_artifact(w, "splat", {"map.ply": lambda p: formats.write_ply(p, to_ply_fields(
        _map_arrays(np.random.default_rng(1))))}, "test-splat-ply")
    g = read_splats(m, 100)
    assert len(g.centers) == 100 and g.total == N_GAUSS and g.opacities.min() > 0.9


def test_errors_name_the_fix(tmp_path):
    from flows.present.cli import main
    from flows.present.viewer import ViewerError, load_scene, start

    with pytest.raises(ViewerError, match="no workdir"):
        load_scene(tmp_path / "nope")
    with pytest.raises(ViewerError, match=r"nothing to view: no run in workdir.*reefmap run --survey"):
        load_scene(tmp_path)
    w = build_workdir(tmp_path, with_splat=False, with_products=False)
    with pytest.raises(ViewerError, match=r"no splat artifact to view .*run the pipeline first: reefmap run"):
        load_scene(w)
    assert main(["view", "--workdir", str(w), "--port", "0"]) == 2
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ViewerError, match=f"cannot listen on 127.0.0.1:{port}.*--port"):
            start(None, "127.0.0.1", port)
        assert main(["view", "--workdir", str(w), "--port", str(port)]) == 2   # before loading anything


def test_populate_makes_a_layer_per_part(workdir):
    import viser

    from flows.present.viewer import load_scene, populate

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layers = populate(server, load_scene(workdir))
    finally:
        server.stop()
    assert set(layers) == {"map", "graph (orange)", "loop (cyan)", "cameras", "tag", "orthomosaic"}
    assert 2 <= len(layers["cameras"]) <= 8
    assert all(n.visible for ns in layers.values() for n in ns)


# -- in a browser ----------------------------------------------------------------------------------


def _hue_count(rgba: np.ndarray, rgb, tol_deg: float = 15.0) -> int:
    """Pixels (opaque, saturated, not dark) whose hue is within ``tol_deg`` of ``rgb``'s: the
    browser's colour management and blending shift a colour's value, not its hue."""
    import cv2

    def hsv(a):
        return cv2.cvtColor(np.asarray(a, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(float)

    px = hsv(rgba[..., :3])
    h0 = hsv([rgb])[0, 0]
    dh = np.abs(px[:, 0] - h0)
    dh = np.minimum(dh, 180.0 - dh) * 2.0            # OpenCV hue is degrees / 2
    opaque = rgba[..., 3].reshape(-1) > 0 if rgba.shape[-1] == 4 else True
    return int(((dh <= tol_deg) & (px[:, 1] >= 90) & (px[:, 2] >= 90) & opaque).sum())


def _north_west(rgba: np.ndarray) -> tuple[float, float] | None:
    """Where (u, v) the orthomosaic's white corner is drawn, when it is in the upper-left quarter of
    the purple ground's bounding box; None otherwise."""
    pv, pu = np.nonzero(np.abs(rgba[..., :3].astype(int) - ORTHO_RGB).max(axis=-1) < 60)
    if len(pu) < 50:
        return None
    u0, u1, v0, v1 = pu.min(), pu.max(), pv.min(), pv.max()
    wv, wu = np.nonzero((rgba[..., :3] >= 230).all(axis=-1) & (rgba[..., 3] == 255))
    inside = (wu >= u0) & (wu <= u1) & (wv >= v0) & (wv <= v1)
    if inside.sum() < 20:
        return None
    u, v = float(wu[inside].mean()), float(wv[inside].mean())
    return (u, v) if u < (u0 + u1) / 2 and v < (v0 + v1) / 2 else None


def test_the_viewer_in_chromium_shows_the_scene(workdir, tmp_path):
    """viser served headless, opened in Chromium (software WebGL): within 30 s the screenshot shows
    the graph (orange) and loop (cyan) polylines, the magenta map and the purple ground layer."""
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium executable on PATH (Debian: apt-get install chromium); "
                    "`playwright install` is not used (it downloads a browser)")
    from playwright.sync_api import sync_playwright

    from flows.present.viewer import COLOURS, load_scene, start
    from storage.formats import read_png

    server = start(load_scene(workdir), "127.0.0.1", 0)
    want = {"graph": COLOURS["graph"], "loop": COLOURS["loop"], "map": SPLAT_RGB, "ground": ORTHO_RGB}
    counts: dict[str, int] = {}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
            try:
                page = browser.new_page(viewport={"width": 640, "height": 480})
                logs: list[str] = []
                page.on("console", lambda m: logs.append(m.text))
                page.goto(f"http://127.0.0.1:{server.get_port()}/", wait_until="load")
                page.wait_for_selector("canvas", timeout=60_000)
                deadline = time.monotonic() + 30.0
                while not server.get_clients() and time.monotonic() < deadline:
                    time.sleep(0.2)
                client = next(iter(server.get_clients().values()))
                while time.monotonic() < deadline:   # the splats are sorted in a worker: poll until drawn
                    # the canvas alone (no panels, no notification over it), as the browser drew it
                    render = client.get_render(480, 640, transport_format="png", timeout=20.0)
                    counts = {k: _hue_count(render, c) for k, c in want.items()}
                    if min(counts.values()) >= 50 and _north_west(render) is not None:
                        break
                    time.sleep(1.0)
                shot = tmp_path / "view.png"
                page.screenshot(path=str(shot))
                img = read_png(shot)
            finally:
                browser.close()
    finally:
        server.stop()
    assert any("Connected" in m for m in logs), logs[-10:]
    assert float(img[..., :3].std()) > 10.0
    import cv2

    cv2.imwrite(str(tmp_path / "render.png"), cv2.cvtColor(render, cv2.COLOR_RGBA2BGRA))
    assert min(counts.values()) >= 50, (counts, logs[-10:], tmp_path / "render.png")
    # north-up: the orthomosaic's white north-west corner is drawn far (up) and left, seen from the south
    assert _north_west(render) is not None, ("no white north-west corner on the orthomosaic", tmp_path / "render.png")
