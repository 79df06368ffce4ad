"""Truth rasters (truth/heightfield.tif, truth/albedo.tif) and the products' evaluation against them."""
from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio

from stages.evaluate_products import Grid, evaluate_products, linear_to_srgb, resample_to
from stages.products.terrain import rugosity
from stages.simulate import load_preset, simulate
from stages.simulate.truth_rasters import NODATA, tag_frame_rasters, write_truth_rasters
from storage.errors import SimulationError


def _f(x, y):
    """A smooth analytic seafloor [m] of world x, y."""
    return 0.2 * np.sin(1.3 * x) + 0.1 * np.cos(0.7 * y) + 0.05 * x * y


def _tiny_scene(n: int = 41, texel: float = 0.05):
    """A scene grid as stages/simulate/scene.py lays it out: sample (i, j) at x = -E + j·texel, y = -E + i·texel."""
    E = (n // 2) * texel
    ax = -E + texel * np.arange(n)
    X, Y = np.meshgrid(ax, ax)
    h = _f(X, Y).astype(np.float32)
    alb = np.stack([0.1 + 0.05 * X + 0.5, 0.3 + 0.1 * Y, np.full_like(X, 0.2)], -1).astype(np.float32)
    return h, alb, E, texel


def test_truth_rasters_identity_land_on_the_right_cell(tmp_path):
    h, alb, E, tx = _tiny_scene()
    r = tag_frame_rasters(h, alb, E, tx, np.eye(4))
    paths = write_truth_rasters(tmp_path, r)
    assert [p.name for p in paths] == ["heightfield.tif", "albedo.tif"]
    with rasterio.open(tmp_path / "heightfield.tif") as ds:
        z = ds.read(1)
        assert ds.crs.to_wkt().startswith('LOCAL_CS["ReefMapGS tag frame"')
        assert ds.nodata == NODATA and ds.dtypes == ("float32",)
        assert ds.transform.a == pytest.approx(tx) and ds.transform.e == pytest.approx(-tx)
        for x, y in ((0.0, 0.0), (0.35, -0.6), (-0.95, 0.8)):     # scene samples: exact
            row, col = ds.index(x, y)
            assert z[row, col] == pytest.approx(_f(x, y), abs=1e-6)
            # the cell centre of that index is the point itself (north-up, centre at +0.5)
            cx, cy = ds.xy(row, col)
            assert (cx, cy) == (pytest.approx(x, abs=1e-9), pytest.approx(y, abs=1e-9))
        assert z[0, 0] == pytest.approx(_f(-E, E), abs=1e-6)           # row 0 is the largest y
    with rasterio.open(tmp_path / "albedo.tif") as ds:
        a = ds.read()
        row, col = ds.index(0.35, -0.6)
        assert a[:, row, col] == pytest.approx([0.1 + 0.05 * 0.35 + 0.5, 0.3 - 0.06, 0.2], abs=1e-6)
    # deterministic bytes (the simulator's same-seed check compares every file)
    other = tmp_path / "again"
    other.mkdir()
    write_truth_rasters(other, r)
    assert (other / "heightfield.tif").read_bytes() == (tmp_path / "heightfield.tif").read_bytes()


def test_truth_rasters_follow_the_tag_pose():
    """A tag turned by 30° about z and moved: the tag-frame cell (x_t, y_t) holds h(T·p) - t_z."""
    h, alb, E, tx = _tiny_scene(n=81, texel=0.025)
    a = math.radians(30.0)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = [0.1, -0.05, 0.03]
    r = tag_frame_rasters(h, alb, E, tx, T)
    x0, g, _, y1, _, _ = r.transform
    for xt, yt in ((0.0, 0.0), (0.4, 0.2), (-0.3, 0.5)):
        col, row = int((xt - x0) / g), int((y1 - yt) / g)
        cx, cy = x0 + (col + 0.5) * g, y1 - (row + 0.5) * g
        pw = T @ [cx, cy, 0.0, 1.0]
        assert r.height_m[row, col] == pytest.approx(_f(pw[0], pw[1]) - 0.03, abs=2e-4)   # bilinear
    assert np.isnan(r.height_m[0, 0])          # the rotated corner is off the scene: nodata
    tilted = np.eye(4)
    tilted[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    with pytest.raises(SimulationError, match="flat tag"):
        tag_frame_rasters(h, alb, E, tx, tilted)


def test_simulate_writes_truth_rasters_matching_the_npz(tmp_path):
    cfg = load_preset("demo", {"camera.width": 160, "camera.height": 90, "max_frames": 2, "reference.points": 300,
                               "scene.margin_m": 1.0, "trajectory.radius_m": 1.5})
    root = tmp_path / "s"
    simulate(cfg, root, seed=5)
    hf = np.load(root / "truth" / "heightfield.npz")
    with rasterio.open(root / "truth" / "heightfield.tif") as ds:
        z = ds.read(1)
        assert ds.transform.a == pytest.approx(cfg.scene.texel_m)
        H = hf["height_m"]
        for i, j in ((0, 0), (H.shape[0] // 2, H.shape[1] // 2), (H.shape[0] - 1, 3)):
            x = float(hf["x0_m"] + j * hf["spacing_m"])
            y = float(hf["y0_m"] + i * hf["spacing_m"])
            row, col = ds.index(x, y)
            assert z[row, col] == pytest.approx(float(H[i, j]), abs=1e-6)
    with rasterio.open(root / "truth" / "albedo.tif") as ds:
        assert ds.count == 3 and ds.shape == z.shape
        a = ds.read()
        assert 0.0 < float(a.min()) and float(a.max()) <= 1.0
        row, col = ds.index(0.0, 0.0)           # the tag's centre is the bitmap (black or white, grey-free)
        assert np.ptp(a[:, row, col]) < 1e-6


# -- the evaluation ----------------------------------------------------------------------------
def _products_on(h_tag: np.ndarray, tf: tuple, rng: np.random.Generator, cell: float = 0.5):
    """Products equal to a truth: DEM = the truth, full coverage, the orthomosaic at half exposure."""
    H, W = h_tag.shape
    alb = rng.uniform(0.05, 0.9, (H, W, 3))
    ortho = np.round(linear_to_srgb(0.5 * alb) * 255).astype(np.uint8)
    return alb, ortho, Grid.from_transform(tf, W, H)


def test_evaluation_zero_error_and_bias():
    h, alb_w, E, tx = _tiny_scene(n=61, texel=0.05)
    r = tag_frame_rasters(h, alb_w, E, tx, np.eye(4))
    rng = np.random.default_rng(0)
    alb, ortho, grid = _products_on(r.height_m, r.transform, rng)
    cov = np.ones(r.height_m.shape)
    cell = 0.5
    rg, site = rugosity(r.height_m, tx, cell)
    f = evaluate_products(r.height_m, cov, ortho, grid, 0.5, cell, rg, site, r.height_m, r.transform,
                          alb, r.transform)
    assert f["dem_rmse_m"] == 0.0 and f["dem_bias_m"] == 0.0
    assert f["site_rugosity_rel_error"] == 0.0 and f["rugosity_cell_rmse"] == 0.0
    assert f["valid_fraction"] == 1.0 and f["dem_cells"] == r.height_m.size
    assert f["ortho_gains"] == pytest.approx([2.0, 2.0, 2.0], rel=0.01)
    assert f["ortho_psnr_db"] > 45.0 > f["ortho_psnr_nogain_db"]   # 8-bit quantisation only / half exposure

    dem = r.height_m + 0.02
    dem[:5, :] = np.nan                          # nodata rows are left out
    low = cov.copy()
    low[-5:, :] = 0.2                            # so are cells below min_coverage
    f2 = evaluate_products(dem, low, ortho, grid, 0.5, cell, *rugosity(dem, tx, cell), r.height_m, r.transform)
    assert f2["dem_bias_m"] == pytest.approx(0.02, abs=1e-6)
    assert f2["dem_rmse_m"] == pytest.approx(0.02, abs=1e-6)
    assert f2["dem_cells"] == (61 - 10) * 61
    assert f2["valid_fraction"] == pytest.approx((61 - 10) / 61, abs=1e-4)
    assert abs(f2["site_rugosity_rel_error"]) < 1e-3     # a constant offset changes no slope
    assert f2["ortho_psnr_db"].startswith("n/a (no truth/albedo.tif")


def test_evaluation_resamples_truth_onto_a_finer_product_grid():
    h, alb_w, E, tx = _tiny_scene(n=61, texel=0.05)
    r = tag_frame_rasters(h, alb_w, E, tx, np.eye(4))
    g = 0.02                                      # product cells 2 cm over the middle of the truth
    W = H = 50
    tf = (-0.5, g, 0.0, 0.5, 0.0, -g)
    X, Y = np.meshgrid(-0.5 + (np.arange(W) + 0.5) * g, 0.5 - (np.arange(H) + 0.5) * g)
    dem = _f(X, Y) - 0.01
    ortho = np.zeros((H, W, 4), np.uint8)
    f = evaluate_products(dem, np.ones((H, W)), ortho, Grid.from_transform(tf, W, H), 0.5, 0.5, *rugosity(dem, g, 0.5),
                          r.height_m, r.transform)
    assert f["dem_bias_m"] == pytest.approx(-0.01, abs=1e-3)    # bilinear of a smooth surface
    assert f["dem_rmse_m"] == pytest.approx(0.01, abs=1e-3)


def test_evaluation_without_truth_is_na():
    rng = np.random.default_rng(1)
    dem = rng.normal(0, 0.01, (20, 30))
    grid = Grid.from_transform((0.0, 0.1, 0.0, 2.0, 0.0, -0.1), 30, 20)
    f = evaluate_products(dem, np.ones((20, 30)), np.zeros((20, 30, 4), np.uint8), grid, 0.5, 1.0,
                          *rugosity(dem, 0.1, 1.0), None)
    for k in ("dem_rmse_m", "dem_bias_m", "site_rugosity_rel_error", "rugosity_cell_rmse"):
        assert f[k] == "n/a (no truth/heightfield.tif)"
    assert f["ortho_psnr_db"] == "n/a (no truth/albedo.tif)"
    assert f["valid_fraction"] == 1.0 and isinstance(f["site_rugosity"], float)
    # truth that does not overlap the product grid
    far = (100.0, 0.1, 0.0, 100.0, 0.0, -0.1)
    f2 = evaluate_products(dem, np.ones((20, 30)), np.zeros((20, 30, 4), np.uint8), grid, 0.5, 1.0,
                           *rugosity(dem, 0.1, 1.0), np.zeros((5, 5)), far)
    assert f2["dem_rmse_m"].startswith("n/a (no DEM cell")
    with pytest.raises(ValueError, match="north-up"):
        resample_to(grid, np.zeros((5, 5)), (0.0, 0.1, 0.01, 0.0, 0.0, -0.1), "truth heightfield")
    with pytest.raises(ValueError, match="dem has shape"):
        evaluate_products(dem[:5], np.ones((20, 30)), np.zeros((20, 30, 4), np.uint8), grid, 0.5, 1.0,
                          *rugosity(dem, 0.1, 1.0), None)


# -- the node: products artifact + ingest artifact -> figures ----------------------------------
class _Art:
    """Stand-in for a Manifest: only ``path`` is read."""

    def __init__(self, root):
        self.root = root

    def path(self, rel: str = ""):
        return self.root / rel


def _write(path, bands: np.ndarray, tf: tuple, dtype: str, nodata=None) -> None:
    from rasterio.crs import CRS
    from rasterio.transform import Affine

    from stages.products.rasters import LOCAL_CRS_WKT

    bands = bands[None] if bands.ndim == 2 else bands
    with rasterio.open(path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1], count=bands.shape[0],
                       dtype=dtype, crs=CRS.from_wkt(LOCAL_CRS_WKT), transform=Affine.from_gdal(*tf),
                       nodata=nodata) as ds:
        ds.write(bands.astype(dtype))


def test_node_reads_the_artifacts_and_the_truth(tmp_path):
    import json

    from flows.nodes.evaluate_products import evaluate_products as node
    from storage import formats
    from storage.survey import IngestedSurvey, SurveyMeta
    from survey_factory import SURVEY_YAML

    h, alb_w, E, tx = _tiny_scene(n=61, texel=0.05)
    r = tag_frame_rasters(h, alb_w, E, tx, np.eye(4))
    root, ing, prod, out = (tmp_path / d for d in ("survey", "ingest", "products", "out"))
    for d in (root / "truth", ing, prod, out):
        d.mkdir(parents=True)
    formats.write_json(ing / "survey.json", IngestedSurvey(SurveyMeta.model_validate(SURVEY_YAML), root).to_json())
    dem = r.height_m + 0.01
    dem[:3] = np.nan
    cell = 0.5
    rg, site = rugosity(dem, tx, cell)
    _write(prod / "dem.tif", np.nan_to_num(dem, nan=NODATA), r.transform, "float32", NODATA)
    _write(prod / "coverage.tif", np.where(np.isnan(dem), 0.0, 1.0), r.transform, "float32")
    rgba = np.concatenate([np.round(linear_to_srgb(0.8 * r.albedo) * 255), np.full(dem.shape + (1,), 255.0)], -1)
    _write(prod / "orthomosaic.tif", np.moveaxis(rgba, -1, 0), r.transform, "uint8")
    rug_tf = (r.transform[0], cell, 0.0, r.transform[3], 0.0, -cell)
    _write(prod / "rugosity.tif", np.nan_to_num(rg, nan=NODATA), rug_tf, "float32", NODATA)
    formats.write_json(prod / "products.json", {"min_coverage": 0.5, "rugosity_cell_m": cell, "site_rugosity": site})

    f = node.fn(out, None, products=_Art(prod), ingest=_Art(ing))
    assert f["dem_rmse_m"].startswith("n/a (no truth/heightfield.tif")     # no truth rasters yet
    assert not (out / "dem_error.tif").exists()
    write_truth_rasters(root / "truth", r)
    f = node.fn(out, None, products=_Art(prod), ingest=_Art(ing))
    assert f["dem_bias_m"] == pytest.approx(0.01, abs=1e-6) and f["dem_rmse_m"] == pytest.approx(0.01, abs=1e-6)
    assert f["dem_cells"] == 58 * 61
    assert abs(f["site_rugosity_rel_error"]) < 1e-4
    assert f["ortho_psnr_db"] > 40.0
    json.dumps(f)  # figures are plain JSON
    with rasterio.open(out / "dem_error.tif") as ds:
        e = ds.read(1)
        assert ds.nodata == NODATA and tuple(ds.transform.to_gdal()) == pytest.approx(r.transform)
        assert (e[:3] == NODATA).all() and np.allclose(e[3:], 0.01, atol=1e-6)


def test_hillshade_of_planes():
    """gdaldem's shading: a flat floor at sin(altitude); a plane facing the sun at 1; NaN stays NaN."""
    from flows.present.report import hillshade

    flat = np.zeros((6, 6))
    assert np.allclose(hillshade(flat, 0.1, altitude_deg=45.0), math.sin(math.radians(45.0)))
    g = 0.1
    X, Y = _grid_xy(8, 8, g)
    # a plane falling towards the north-west sun (azimuth 315) at 45 degrees: its normal is the sun
    s = math.tan(math.radians(45.0)) / math.sqrt(2)
    facing = s * X - s * Y            # rises to the south-east
    hs = hillshade(facing, g, azimuth_deg=315.0, altitude_deg=45.0)
    assert np.allclose(hs[1:-1, 1:-1], 1.0, atol=1e-9)
    holed = flat.copy()
    holed[2, 2] = np.nan
    assert np.isnan(hillshade(holed, g)[1:4, 1:4]).all()


def _grid_xy(h: int, w: int, g: float):
    return np.meshgrid((np.arange(w) + 0.5) * g, -(np.arange(h) + 0.5) * g)
