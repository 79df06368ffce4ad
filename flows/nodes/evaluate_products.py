"""evaluate_products node: the reef products (DEM, orthomosaic, rugosity) against the survey's
truth/heightfield.tif and truth/albedo.tif (``stages.evaluate_products``).

Reads the ``products`` artifact's dem.tif, coverage.tif, orthomosaic.tif, rugosity.tif and
products.json (grid, min_coverage, rugosity_cell_m, site_rugosity); nodata (-9999.0 on disk) is
NaN in memory. A survey without the truth rasters still evaluates: those figures read "n/a (why)".
Artifact: ``dem_error.tif`` (DEM - truth [m] on the products' grid, nodata -9999.0; only with
truth/heightfield.tif), and the figures.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from flows.stage import stage
from stages import evaluate_products as alg
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)


def read_raster(path: Path) -> tuple[np.ndarray, tuple]:
    """(bands [H, W] or [H, W, C] float64 with NaN for nodata, GDAL 6-tuple transform)."""
    import rasterio

    try:
        with rasterio.open(path) as ds:
            a = ds.read().astype(np.float64)
            if ds.nodata is not None:
                a[a == ds.nodata] = np.nan
            tf = tuple(ds.transform.to_gdal())
    except rasterio.errors.RasterioIOError as ex:
        raise StageError(f"evaluate_products: cannot read the raster {path} ({ex}); "
                         "re-run the stage that wrote it") from ex
    return (a[0] if a.shape[0] == 1 else np.moveaxis(a, 0, -1)), tf


def write_error_raster(path: Path, err: np.ndarray, transform: tuple) -> None:
    """dem_error.tif: DEM - truth [m], float32, nodata -9999.0, on the products' grid and CRS
    (written as the products' rasters are: :func:`stages.products.rasters.write_cog`)."""
    from stages.products import rasters

    rasters.write_cog(path, np.asarray(err, np.float32), transform, rasters.LOCAL_CRS_WKT, rasters.NODATA,
                      "DEM - truth [m] on the evaluated cells", ("dem_minus_truth_m",))


@stage("evaluate_products", version="1")
def evaluate_products(out: Path, cfg, products: Manifest, ingest: Manifest) -> dict:
    """DEM RMSE / bias, rugosity error (site and per cell) and orthomosaic PSNR against truth/."""
    meta = formats.read_json(products.path("products.json"))
    try:
        min_cov, cell = float(meta["min_coverage"]), float(meta["rugosity_cell_m"])
        site = meta.get("site_rugosity")
        site = float("nan") if site is None else float(site)
    except (KeyError, TypeError, ValueError) as ex:
        raise StageError(f"evaluate_products: {products.path('products.json')}: needs numeric 'min_coverage', "
                         f"'rugosity_cell_m' and 'site_rugosity' ({ex}); re-run the products stage") from ex
    dem, tf = read_raster(products.path("dem.tif"))
    cov, _ = read_raster(products.path("coverage.tif"))
    ortho, _ = read_raster(products.path("orthomosaic.tif"))
    rug, _ = read_raster(products.path("rugosity.tif"))
    grid = alg.Grid.from_transform(tf, dem.shape[1], dem.shape[0])
    truth = IngestArtifact(ingest).survey.truth_dir
    th = ta = None
    t_tf = a_tf = None
    if (truth / "heightfield.tif").is_file():
        th, t_tf = read_raster(truth / "heightfield.tif")
    if (truth / "albedo.tif").is_file():
        ta, a_tf = read_raster(truth / "albedo.tif")
    figs = alg.evaluate_products(dem, np.nan_to_num(cov, nan=0.0), np.nan_to_num(ortho, nan=0.0), grid, min_cov,
                                 cell, rug, site, th, t_tf, ta, a_tf)
    if th is not None:
        write_error_raster(out / "dem_error.tif", alg.dem_error(dem, np.nan_to_num(cov, nan=0.0), grid, min_cov,
                                                               th, t_tf), tf)
    logger.info("evaluate_products: DEM RMSE %s m, bias %s m over %s cells; site rugosity %s (truth %s, rel. "
                "error %s); orthomosaic PSNR %s dB", figs["dem_rmse_m"], figs["dem_bias_m"],
                figs.get("dem_cells", 0), figs["site_rugosity"], figs["site_rugosity_truth"],
                figs["site_rugosity_rel_error"], figs["ortho_psnr_db"])
    return figs
