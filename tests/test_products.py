"""The products stage (stages/products/ortho.py, rasters.py, flows/nodes/products.py): the orthographic
render against closed forms, the rasters' metadata, UTM, the memory guard, and the node end to end."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stages.products import ortho, rasters
from stages.render.types import ALPHA_MAX, LOWPASS
from storage.errors import StageError


def _render(means, sigma, opac, cols, grid, backend="cpu", chunk=ortho.DEFAULT_CHUNK_PX):
    means = np.asarray(means, np.float64)
    return ortho.render_ortho(means, np.log(np.full(len(means), sigma)), np.asarray(opac, np.float64),
                              np.asarray(cols, np.float64), grid, backend, chunk)


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_one_gaussian_has_its_exact_orthographic_footprint_height_and_colour(backend):
    """A Gaussian N(mu, s^2 I) seen straight down: alpha(x, y) = o exp(-|xy - mu_xy|^2 / 2 s_eff^2) with
    s_eff^2 = s^2 + 0.3 gsd^2 (the 3DGS low-pass), its height mu_z, its colour, centred on mu_xy."""
    gsd, s, o = 0.01, 0.03, 0.8
    mu = np.array([0.123, -0.047, 0.35])
    grid = ortho.Grid(-0.3, 0.3, gsd, 60, 60)
    r = _render([mu], s, [o], [[0.2, 0.5, 0.9]], grid, backend)
    col, row = np.meshgrid(np.arange(60), np.arange(60))
    x, y = grid.x0 + (col + 0.5) * gsd, grid.y1 - (row + 0.5) * gsd
    d2 = (x - mu[0]) ** 2 + (y - mu[1]) ** 2
    s_eff2 = s * s + LOWPASS * gsd * gsd
    expect = np.minimum(o * np.exp(-0.5 * d2 / s_eff2), ALPHA_MAX)
    radius_px = math.ceil(3 * math.sqrt(s_eff2 / gsd**2 + math.sqrt(0.1)))
    u, v = (mu[0] - grid.x0) / gsd, (grid.y1 - mu[1]) / gsd
    inside = (np.abs(col + 0.5 - u) < radius_px - 1) & (np.abs(row + 0.5 - v) < radius_px - 1) & (expect >= 1 / 255)
    np.testing.assert_allclose(r.coverage[inside], expect[inside], rtol=2e-5, atol=1e-6)
    assert r.coverage[d2 > (radius_px + 2) ** 2 * gsd**2].max() == 0.0
    on = r.coverage > 0
    np.testing.assert_allclose(r.height[on], mu[2], atol=1e-5)
    np.testing.assert_allclose(r.rgb[on], np.broadcast_to([0.2, 0.5, 0.9], r.rgb[on].shape), atol=1e-5)
    assert np.isnan(r.height[~on]).all()
    w = r.coverage / r.coverage.sum()   # the footprint's centroid and second moment are the marginal's
    assert abs((w * x).sum() - mu[0]) < 1e-4 and abs((w * y).sum() - mu[1]) < 1e-4
    # the second moment: s_eff^2, less what the 3DGS cut-offs (alpha < 1/255, the 3-sigma square) remove
    square = (np.abs(col + 0.5 - u) <= radius_px) & (np.abs(row + 0.5 - v) <= radius_px)
    cut = np.where(square & (expect >= 1 / 255), expect, 0.0)
    moment = lambda a: (a * d2).sum() / a.sum() / 2  # noqa: E731
    assert moment(r.coverage) == pytest.approx(moment(cut), rel=2e-3)
    assert moment(cut) == pytest.approx(s_eff2, rel=0.04)


def test_stacked_gaussians_composite_top_down():
    """Two Gaussians over the same point: the upper one first (coverage a1 + (1 - a1) a2, expected
    height (a1 z1 + (1 - a1) a2 z2) / coverage), whatever their order in the arrays."""
    gsd, s = 0.01, 0.05
    grid = ortho.Grid(-0.1, 0.1, gsd, 20, 20)
    means = [[0.005, -0.005, -0.2], [0.005, -0.005, 0.4]]   # exactly on a pixel centre; the lower one first
    r = _render(means, s, [0.9, 0.6], [[1, 0, 0], [0, 0, 1]], grid)
    c = (10, 10)   # the pixel (row 10, col 10) centred at (0.005, -0.005)
    a_top, a_low = 0.6, 0.9
    cov = a_top + (1 - a_top) * a_low
    assert r.coverage[c] == pytest.approx(cov, abs=1e-6)
    assert r.height[c] == pytest.approx((a_top * 0.4 + (1 - a_top) * a_low * -0.2) / cov, abs=1e-5)
    np.testing.assert_allclose(r.rgb[c], [(1 - a_top) * a_low / cov, 0, a_top / cov], atol=1e-5)


def test_chunks_and_backends_agree():
    rng = np.random.default_rng(3)
    n = 400
    means = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.normal(0, 0.05, n)]
    opac, cols = rng.uniform(0.2, 0.95, n), rng.uniform(0, 1, (n, 3))
    sig = np.exp(rng.uniform(np.log(0.005), np.log(0.03), n))
    ls = np.log(sig)
    grid = ortho.grid_for(means, ls, opac, 0.01)
    whole = ortho.render_ortho(means, ls, opac, cols, grid, "cpu", chunk_px=1024)
    tiled = ortho.render_ortho(means, ls, opac, cols, grid, "cpu", chunk_px=32)
    ref = ortho.render_ortho(means, ls, opac, cols, grid, "reference", chunk_px=48)
    for other in (tiled, ref):
        np.testing.assert_allclose(other.coverage, whole.coverage, atol=2e-5)
        np.testing.assert_allclose(np.nan_to_num(other.height), np.nan_to_num(whole.height), atol=1e-4)
        np.testing.assert_allclose(other.rgb, whole.rgb, atol=1e-4)
    # the grid holds every footprint: nothing reaches its edge
    assert whole.coverage[0].max() == whole.coverage[-1].max() == 0.0


def test_mean_ground_pixel_is_height_over_fx():
    """A flat carpet of Gaussians at z = 0.1 and cameras 2.1 m up with fx 400 px: GSD = 2.0 / 400."""
    xs = np.arange(-1.0, 1.0, 0.02)
    X, Y = np.meshgrid(xs, xs)
    means = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 0.1)]
    n = len(means)
    cams = np.array([[0.0, 0.0, 2.1], [0.3, -0.2, 2.1], [5.0, 5.0, 2.1]])   # the last has no map below it
    gp = ortho.mean_ground_pixel(cams, np.full(3, 400.0), means, np.log(np.full(n, 0.02)), np.full(n, 0.9),
                                 np.full((n, 3), 0.5), 0.5)
    assert gp.frames == 2
    assert gp.gsd_m == pytest.approx(2.0 / 400.0, rel=1e-3)


def test_a_grid_past_max_pixels_is_refused_before_any_work():
    grid = ortho.Grid(0.0, 100.0, 0.001, 100_000, 100_000)
    with pytest.raises(StageError) as e:
        ortho.check_size(grid, 100_000_000)
    msg = str(e.value)
    for w in ("products.gsd_m", "products.max_pixels", "100,000 x 100,000", "GiB"):
        assert w in msg, (w, msg)
    ortho.check_size(ortho.Grid(0.0, 1.0, 0.01, 100, 100), 10_000)   # at the cap: fine


def test_cog_carries_crs_transform_nodata_and_overviews(tmp_path):
    import rasterio

    a = np.linspace(0, 1, 700 * 600, dtype=np.float32).reshape(600, 700)
    a[:50, :50] = np.nan
    tf = (-3.5, 0.01, 0.0, 3.0, 0.0, -0.01)
    rasters.write_cog(tmp_path / "d.tif", a, tf, rasters.LOCAL_CRS_WKT, rasters.NODATA, "test", ("height_m",))
    rgba = np.zeros((4, 600, 700), np.uint8)
    rgba[3, 100:] = 255
    rasters.write_cog(tmp_path / "o.tif", rgba, tf, rasters.LOCAL_CRS_WKT, None)
    with rasterio.open(tmp_path / "d.tif") as d:
        assert rasters.LOCAL_CRS_NAME in d.crs.to_wkt()
        assert d.transform.to_gdal() == tf
        assert d.nodata == rasters.NODATA and d.dtypes == ("float32",)
        assert d.overviews(1) and d.profile["tiled"] and d.profile["blockxsize"] == 256
        b = d.read(1)
        assert (b[:50, :50] == rasters.NODATA).all() and np.array_equal(b[50:], a[50:])
        assert d.descriptions == ("height_m",)
    with rasterio.open(tmp_path / "o.tif") as o:
        assert o.count == 4 and o.colorinterp[3].name == "alpha" and o.overviews(1)
    first = (tmp_path / "d.tif").read_bytes()
    rasters.write_cog(tmp_path / "d.tif", a, tf, rasters.LOCAL_CRS_WKT, rasters.NODATA, "test", ("height_m",))
    assert (tmp_path / "d.tif").read_bytes() == first   # deterministic bytes


@pytest.mark.parametrize("lat, lon, zone, epsg", [
    (18.32, -64.72, 20, 32620),      # St John, US Virgin Islands (Tektite)
    (-16.9, 145.8, 55, 32755),       # Great Barrier Reef off Cairns
    (60.0, 5.0, 32, 32632),          # Norway exception (32V)
    (78.0, 15.0, 33, 32633),         # Svalbard exception (33X)
    (0.0, 179.9, 60, 32660),         # next to the antimeridian
    (-0.5, -180.0, 1, 32701),
])
def test_utm_zone(lat, lon, zone, epsg):
    assert rasters.utm_zone(lat, lon) == (zone, lat >= 0)
    assert rasters.utm_frame(lat, lon).epsg == epsg


def test_utm_frame_places_and_orients_the_tag_frame():
    from rasterio.warp import transform

    lat, lon = 18.32, -64.72
    f = rasters.utm_frame(lat, lon, heading_deg=30.0)
    (e,), (n,) = transform("EPSG:4326", "EPSG:32620", [lon], [lat])
    assert (f.easting_m, f.northing_m) == pytest.approx((e, n), abs=1e-6)
    assert 0.9996 <= f.scale < 1.001
    gamma = f.grid_azimuth_deg - 30.0     # meridian convergence: small, west of the central meridian
    assert abs(gamma) < 2.0
    t = f.transform_of((0.0, 1.0, 0.0, 0.0, 0.0, -1.0))
    # pixel (1, 0)'s corner is the tag frame's (1, 0): one scaled metre along the grid azimuth
    e1, n1 = t[0] + t[1], t[3] + t[4]
    assert math.degrees(math.atan2(e1 - e, n1 - n)) == pytest.approx(f.grid_azimuth_deg, abs=1e-9)
    assert math.hypot(e1 - e, n1 - n) == pytest.approx(f.scale, rel=1e-9)
    with pytest.raises(StageError, match="tag.latitude_deg"):
        rasters.utm_zone(85.0, 0.0)


def _artifacts(tmp_path, lat_lon=None):
    """Hand-made splat, rectify and ingest artifacts: a sloped carpet of Gaussians and four cameras."""
    import pandas as pd

    from stages.splat.gaussians import GaussianMap, LearningRates, logit, rgb_to_sh
    from storage import formats
    from storage.store import Manifest
    from storage.survey import IngestedSurvey, SurveyMeta
    from survey_factory import SURVEY_YAML

    def art(stage, d):
        return Manifest(stage=stage, key="k", root=str(d), inputs={}, config={}, code_version="", files=(),
                        figures={}, created_s=0.0, wall_s=0.0, digest=f"art:{stage}")

    xs = np.arange(-0.6, 0.6, 0.015)
    X, Y = np.meshgrid(xs, xs)
    Z = 0.2 * X + 0.05 * np.sin(6 * Y)
    means = np.c_[X.ravel(), Y.ravel(), Z.ravel()].astype(np.float32)
    n = len(means)
    rgb = np.c_[0.5 + 0.4 * np.sin(3 * X.ravel()), np.full(n, 0.4), np.full(n, 0.6)]
    g = GaussianMap({"means": means, "log_scales": np.full((n, 1), np.log(0.012), np.float32),
                     "opacity_logits": np.full((n, 1), logit(0.9), np.float32),
                     "sh_dc": rgb_to_sh(rgb).astype(np.float32)}, LearningRates(1e-4, 1e-3, 1e-2, 1e-3))
    sp, rc, ig = (tmp_path / k for k in ("splat", "rectify", "ingest"))
    for d in (sp, rc, ig):
        d.mkdir()
    (sp / "map.npz").write_bytes(g.to_npz_bytes())
    names = [f"{k}.png" for k in range(4)]
    traj = pd.DataFrame({"stamp_s": np.arange(4.0), "name": names, "x": [-0.3, 0.3, 0.3, -0.3],
                         "y": [-0.3, -0.3, 0.3, 0.3], "z": np.full(4, 1.5), "qw": 1.0, "qx": 0.0, "qy": 0.0,
                         "qz": 0.0})
    formats.write_table(sp / "trajectory_map.parquet", traj)
    rows = []
    for nm in names:
        fd = rc / nm
        fd.mkdir()
        formats.write_json(fd / "intrinsics.json", {"crop": {"K": [[300.0, 0, 160], [0, 300.0, 90], [0, 0, 1]],
                                                              "width": 320, "height": 180}})
        rows.append({"stamp_s": 0.0, "name": nm, "ok": True, "reason": "", "artifact": str(fd)})
    formats.write_table(rc / "frames.parquet", pd.DataFrame(rows))
    extra = {} if lat_lon is None else {"tag": {"latitude_deg": lat_lon[0], "longitude_deg": lat_lon[1],
                                                "heading_deg": 45.0}}
    rec = IngestedSurvey(SurveyMeta.model_validate({**SURVEY_YAML, **extra}), tmp_path / "survey")
    formats.write_json(ig / "survey.json", rec.to_json())
    return art("splat", sp), art("rectify", rc), art("ingest", ig)


def test_the_node_writes_every_raster_and_its_record(tmp_path):
    import rasterio

    from flows.nodes.products import RASTERS, products
    from flows.runs import new_run
    from stages.products.config import ProductsSection

    splat, rect, ing = _artifacts(tmp_path, lat_lon=(-16.9, 145.8))
    ctx = new_run(tmp_path / "work", "{}", ["products"], ["test"])
    m = products.run(ctx, ProductsSection(), splat=splat, ingest=ing, rectify=rect, backend="cpu:test")
    f = m.figures
    # cameras 1.5 m above a surface near z = 0 (+-0.12), fx 300 px
    assert f["gsd_m"] == pytest.approx(1.5 / 300, rel=0.03)
    assert 0.5 < f["valid_fraction"] <= 1.0 and f["utm_epsg"] == 32755
    # chain-and-tape of z = 0.2 x + 0.05 sin(6 y): x profiles sqrt(1 + 0.04), y profiles ~ 1.0112
    assert 1.01 < f["site_rugosity"] < 1.025
    meta = json.loads(m.path("products.json").read_text())
    for k in ("gsd_m", "width", "height", "transform", "crs_wkt", "min_coverage", "rugosity_cell_m",
              "site_rugosity", "site_surface_area_ratio", "valid_fraction", "utm_epsg"):
        assert k in meta, k
    for name in RASTERS:
        with rasterio.open(m.path(f"{name}.tif")) as d:
            assert rasters.LOCAL_CRS_NAME in d.crs.to_wkt()
            if name != "rugosity":
                assert (d.width, d.height) == (meta["width"], meta["height"])
                assert d.transform.to_gdal() == tuple(meta["transform"])
        with rasterio.open(m.path(f"utm/{name}.tif")) as u:
            assert u.crs.to_epsg() == 32755
    with rasterio.open(m.path("dem.tif")) as d:
        dem = d.read(1)
        assert d.nodata == -9999.0 and (dem == -9999.0).any()
        tf = d.transform
        rows, cols = np.nonzero(dem != -9999.0)
        x = tf.c + (cols + 0.5) * tf.a
        y = tf.f + (rows + 0.5) * tf.e
        inner = (np.abs(x) < 0.5) & (np.abs(y) < 0.5)
        truth = 0.2 * x + 0.05 * np.sin(6 * y)
        assert np.abs(dem[rows, cols][inner] - truth[inner]).max() < 0.01


def test_the_node_refuses_a_grid_past_max_pixels_before_writing(tmp_path):
    from flows.nodes.products import products
    from flows.runs import new_run
    from stages.products.config import ProductsSection

    splat, rect, ing = _artifacts(tmp_path)
    ctx = new_run(tmp_path / "work", "{}", ["products"], ["test"])
    with pytest.raises(StageError, match="products.max_pixels"):
        products.run(ctx, ProductsSection(gsd_m=0.0005, max_pixels=1_000_000), splat=splat, ingest=ing,
                     rectify=rect, backend="cpu:test")
    assert not list((tmp_path / "work" / "artifacts").glob("products/*"))


def test_export_copies_the_products_checked(tmp_path):
    from flows.nodes.products import products
    from flows.present.export import ExportReport, RunArtifacts, export_products
    from flows.runs import new_run
    from stages.products.config import ProductsSection

    splat, rect, ing = _artifacts(tmp_path)
    ctx = new_run(tmp_path / "work", "{}", ["products"], ["test"])
    m = products.run(ctx, ProductsSection(gsd_m=0.01), splat=splat, ingest=ing, rectify=rect, backend="cpu:test")
    rep = ExportReport("r1", str(tmp_path / "out"))
    export_products(RunArtifacts("r1", {"products": m}, {}, {}), tmp_path / "out" / "products", rep)
    names = sorted(p.name for p in (tmp_path / "out" / "products").iterdir())
    assert names == ["coverage.tif", "dem.tif", "orthomosaic.tif", "products.json", "rugosity.tif", "slope.tif"]
    assert not rep.missing   # no tag position in this survey: no utm/
    rep2 = ExportReport("r2", str(tmp_path / "out2"))
    export_products(RunArtifacts("r2", {}, {"products": "not run"}, {}), tmp_path / "out2", rep2)
    assert "products" in rep2.missing[0] and "products.enabled" in rep2.missing[0]


def test_a_map_nothing_of_which_shows_gives_empty_products_not_a_failed_run(tmp_path):
    """A degenerate map (every Gaussian under 1/255 opacity, as a 4-frame test survey's can be):
    the products are empty rasters (coverage 0, DEM all nodata) on the grid of its means, the
    ground pixel comes from the height above its median Gaussian, and evaluate_products says n/a."""
    import rasterio

    from flows.nodes.evaluate_products import read_raster
    from flows.nodes.products import products
    from flows.runs import new_run
    from stages import evaluate_products as ev
    from stages.products import ortho
    from stages.products.config import ProductsSection
    from stages.splat.gaussians import GaussianMap, logit

    splat, rect, ing = _artifacts(tmp_path)
    g, extra = GaussianMap.from_npz(splat.path("map.npz"))
    n = g.num
    npz = dict(np.load(splat.path("map.npz")))
    npz["param/opacity_logits"] = np.full((n, 1), logit(0.001), np.float32)
    np.savez(splat.path("map.npz"), **npz)
    ctx = new_run(tmp_path / "work", "{}", ["products"], ["test"])
    m = products.run(ctx, ProductsSection(), splat=splat, ingest=ing, rectify=rect, backend="cpu:test")
    f = m.figures
    assert f["valid_fraction"] == 0.0 and f["site_rugosity"] is None
    assert f["gsd_m"] == pytest.approx(1.5 / 300, rel=0.2)   # cameras 1.5 m above the means' median z ~ 0
    with rasterio.open(m.path("dem.tif")) as d:
        assert (d.read(1) == -9999.0).all()
    dem, tf = read_raster(m.path("dem.tif"))
    cov, _ = read_raster(m.path("coverage.tif"))
    rgba, _ = read_raster(m.path("orthomosaic.tif"))
    rug, _ = read_raster(m.path("rugosity.tif"))
    figs = ev.evaluate_products(dem, np.nan_to_num(cov), np.nan_to_num(rgba), ev.Grid.from_transform(tf, dem.shape[1], dem.shape[0]),
                                0.5, 1.0, rug, float("nan"), np.zeros(dem.shape, np.float32), tf, None, None)
    assert str(figs["dem_rmse_m"]).startswith("n/a")
    empty = ortho.grid_for(np.zeros((0, 3)), np.zeros(0), np.zeros(0), 0.01)   # no Gaussian at all: a cell at the tag
    assert (empty.width, empty.height) == (1, 1) and [float(c[0]) for c in empty.col_row(np.zeros(1), np.zeros(1))] == [0.5, 0.5]
