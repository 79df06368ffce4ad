"""products node: the reef products of the final map (``stages.products``); the group's wiring (products,
then evaluate_products) is in flows/reconstruct.py, so that neither node's key depends on the other's code.

Artifact (all rasters on one north-up grid in the tag frame, cloud-optimised GeoTIFFs with
overviews, CRS the engineering CRS "ReefMapGS tag frame"; pixel (col, row) centred at
x = x0 + (col + 0.5) gsd, y = y1 - (row + 0.5) gsd; nodata -9999.0):

- ``orthomosaic.tif``: 4 bands uint8 RGBA, the map's sRGB colour straight down, alpha = 255 × coverage;
- ``dem.tif``: float32 height z [m] of the first surface (tag frame, z up), nodata where coverage
  < ``products.min_coverage``;
- ``coverage.tif``: float32 accumulated opacity of the vertical ray, in [0, 1];
- ``slope.tif``: float32 [deg], nodata where the DEM has none;
- ``rugosity.tif``: float32 chain-and-tape ratio per ``products.rugosity_cell_m`` cell (its own
  grid: same origin, cell ``rugosity_cell_m``), nodata in cells with < 50 % valid DEM;
- ``products.json``: gsd_m, gsd_source, width, height, transform (GDAL 6-tuple), crs_wkt,
  min_coverage, rugosity_cell_m, rugosity_transform, site_rugosity, site_surface_area_ratio,
  valid_fraction, utm_epsg (or null) [, utm: zone, easting_m, northing_m, grid_azimuth_deg, scale];
- ``utm/<name>.tif``: the same rasters resampled onto a north-up grid of the tag's UTM zone, when
  survey.yaml gives ``tag.latitude_deg`` and ``tag.longitude_deg`` (and ``products.utm``).
"""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from flows.progress import Progress
from flows.stage import stage
from stages.products import ortho as ortho_alg
from stages.products import rasters, terrain
from stages.products.config import ProductsSection
from stages.splat.gaussians import PARAMS, rendered_params
from storage import formats
from storage.artifacts import IngestArtifact
from storage.errors import StageError
from storage.store import Manifest

logger = logging.getLogger(__name__)

RASTERS = ("orthomosaic", "dem", "coverage", "slope", "rugosity")


def resolve_backend(cfg: ProductsSection) -> str:
    """``cpu`` or ``reference`` with the kernels' ISA (a keyed input: the ISA's exp rounds its own way)."""
    from stages.render import cpu as cpu_render
    from storage.errors import RenderError

    if cfg.backend == "reference":
        return "reference"
    try:
        return f"cpu:{cpu_render.kernel_isa()}"
    except RenderError:
        if cfg.backend == "cpu":
            raise
        logger.warning("products: cpu render kernels unavailable, using the slow reference rasteriser")
        return "reference"


def _map_arrays(splat: Manifest) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """means [N, 3] (tag frame), log scales [N], opacity [N], colour [N, 3] of the final map."""
    z = np.load(splat.path("map.npz"))
    return rendered_params({k: z[f"param/{k}"] for k in PARAMS})


def _cameras(splat: Manifest, rectify: Manifest) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres [F, 3] (the poses the map is built with) and fx [F] of the crops it was trained on."""
    traj = formats.read_table(splat.path("trajectory_map.parquet"))
    rect = formats.read_table(rectify.path("frames.parquet")).set_index("name")
    xyz, fx = [], []
    for _, row in traj.iterrows():
        n = str(row["name"])
        if n not in rect.index or not bool(rect.loc[n, "ok"]):
            continue
        intr = formats.read_json(Path(rect.loc[n, "artifact"]) / "intrinsics.json")["crop"]
        xyz.append([row["x"], row["y"], row["z"]])
        fx.append(float(intr["K"][0][0]))
    return np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(fx, np.float64)


def _georef(ingest: Optional[Manifest]) -> Optional[Any]:
    if ingest is None:
        return None
    tag = getattr(IngestArtifact(ingest).survey.meta, "tag", None)
    if tag is None or tag.latitude_deg is None or tag.longitude_deg is None:
        return None
    return tag


@stage("products", version="1")
def products(out: Path, cfg: ProductsSection, splat: Manifest, ingest: Manifest, rectify: Manifest,
             backend: str) -> dict:
    """Orthographic render of the final map, DEM, slope, rugosity, as COGs (module docstring)."""
    t0 = time.perf_counter()
    means, log_scales, opacity, colors = _map_arrays(splat)
    kind = backend.split(":")[0]
    if cfg.gsd_m is not None:
        gsd, source = float(cfg.gsd_m), "products.gsd_m"
    elif len(means) == 0:   # nothing to measure a ground pixel on: the products are one empty cell at the tag
        gsd, source = 0.01, "n/a (the map has no Gaussian; 1 cm for its one empty cell)"
    else:
        cam, fx = _cameras(splat, rectify)
        gp = ortho_alg.mean_ground_pixel(cam, fx, means, log_scales, opacity, colors, cfg.min_coverage, kind)
        gsd = float(np.float32(gp.gsd_m))   # rounded so that the grid (and its key-free bytes) is stable
        source = (f"auto: mean ground pixel of {gp.frames} frames (mean height {gp.mean_height_m:.3f} m above "
                  f"the map)")
    grid = ortho_alg.grid_for(means, log_scales, opacity, gsd)
    ortho_alg.check_size(grid, cfg.max_pixels)
    t1 = time.perf_counter()
    with Progress(ortho_alg.chunks(grid), "products", unit="chunks") as prog:
        o = ortho_alg.render_ortho(means, log_scales, opacity, colors, grid, kind, progress=prog.update)
    t2 = time.perf_counter()
    valid = o.coverage >= cfg.min_coverage
    dem = np.where(valid, o.height, np.nan)
    slope = terrain.slope_deg(dem, gsd)
    rug, site_rug = terrain.rugosity(dem, gsd, cfg.rugosity_cell_m)
    sar = terrain.surface_area_ratio(dem, gsd)
    rgba = np.concatenate([np.round(o.rgb * 255.0), np.round(o.coverage * 255.0)[..., None]], -1)
    rgba = np.moveaxis(np.clip(rgba, 0, 255).astype(np.uint8), -1, 0)
    tf = grid.transform
    rug_tf = (grid.x0, cfg.rugosity_cell_m, 0.0, grid.y1, 0.0, -cfg.rugosity_cell_m)
    wkt = rasters.LOCAL_CRS_WKT
    t3 = time.perf_counter()
    rasters.write_cog(out / "orthomosaic.tif", rgba, tf, wkt, None, "orthomosaic (sRGB, alpha = coverage)",
                      ("red", "green", "blue", "alpha"))
    rasters.write_cog(out / "dem.tif", dem.astype(np.float32), tf, wkt, rasters.NODATA,
                      "DEM: height z [m] of the first surface, tag frame (z up)", ("height_m",))
    rasters.write_cog(out / "coverage.tif", o.coverage.astype(np.float32), tf, wkt, None,
                      "coverage: accumulated opacity straight down", ("coverage",))
    rasters.write_cog(out / "slope.tif", slope.astype(np.float32), tf, wkt, rasters.NODATA, "slope [deg]",
                      ("slope_deg",))
    rasters.write_cog(out / "rugosity.tif", rug.astype(np.float32), rug_tf, wkt, rasters.NODATA,
                      f"chain-and-tape rugosity per {cfg.rugosity_cell_m:g} m cell", ("rugosity",))
    tag = _georef(ingest) if cfg.utm else None
    utm = None
    if tag is not None:
        utm = rasters.utm_frame(tag.latitude_deg, tag.longitude_deg,
                                90.0 if tag.heading_deg is None else tag.heading_deg)
        (out / "utm").mkdir()
        for name in RASTERS:
            rasters.write_utm(out / f"{name}.tif", out / "utm" / f"{name}.tif", utm)
    t4 = time.perf_counter()

    def fin(v: float, nd: int) -> Optional[float]:
        return round(float(v), nd) if math.isfinite(v) else None

    figs = {
        "gsd_m": round(gsd, 6), "gsd_source": source, "width": grid.width, "height": grid.height,
        "gaussians": int(len(means)), "valid_fraction": round(float(valid.mean()), 6),
        "valid_area_m2": round(float(valid.sum()) * gsd * gsd, 3),
        "site_rugosity": fin(site_rug, 6), "site_surface_area_ratio": fin(sar, 6),
        "dem_min_m": fin(np.nanmin(dem), 4) if valid.any() else None,
        "dem_max_m": fin(np.nanmax(dem), 4) if valid.any() else None,
        "utm_epsg": utm.epsg if utm is not None else None,
    }
    meta = {**figs, "transform": list(tf), "crs_wkt": wkt, "min_coverage": cfg.min_coverage,
            "rugosity_cell_m": cfg.rugosity_cell_m, "rugosity_transform": list(rug_tf), "nodata": rasters.NODATA,
            "backend": backend, "utm": utm._asdict() if utm is not None else None}
    formats.write_json(out / "products.json", meta)
    logger.info("products: %d x %d px at %.2f mm (%s); DEM valid %.1f %% (%.2f m²); site rugosity %s, "
                "surface-area ratio %s%s", grid.width, grid.height, gsd * 1000, source, 100 * figs["valid_fraction"],
                figs["valid_area_m2"], figs["site_rugosity"], figs["site_surface_area_ratio"],
                f"; UTM copies in EPSG:{utm.epsg}" if utm else "")
    figs["timings"] = {"gsd_s": round(t1 - t0, 3), "render_s": round(t2 - t1, 3), "terrain_s": round(t3 - t2, 3),
                       "write_s": round(t4 - t3, 3), "wall_s": round(t4 - t0, 3)}
    return figs

