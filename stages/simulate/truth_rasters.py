"""The scene's truth as GeoTIFF rasters in the tag frame: truth/heightfield.tif and truth/albedo.tif.

The products (orthomosaic, DEM) are rasters in the graph's world frame, which is the tag's frame
(T_world_tag held at identity; z up along gravity). The simulator's scene lives in its own world
frame; truth/tag_pose.json gives T_world_tag (identity for every simulated survey: the tag lies
flat at the world origin). A tag-frame point p_t is the world point T_world_tag · p_t, so a
tag-frame raster cell (x_t, y_t) samples the scene at the world (x, y) of R_xy (x_t, y_t) + t_xy
and its height is h(x, y) - t_z. That needs the tag's z along the world's z (a flat tag); any other
T_world_tag is refused.

Grid: the scene's texel, one cell per scene sample, north-up like the products (row 0 at the
largest y): cell (col, row) has its centre at x = x0 + (col + 0.5)·texel, y = y1 - (row + 0.5)·texel
with x0 = -E - texel/2 and y1 = E + texel/2, so with T_world_tag = I each cell is exactly one scene
sample (scene row i = n - 1 - raster row). Cells whose world point falls off the scene are nodata.

- heightfield.tif: 1 band float32 z [m], nodata -9999.0.
- albedo.tif: 3 bands float32 linear sRGB reflectance in [0, 1] (the scene's albedo with its baked
  shading, the tag bitmap composited on top as the renderer does), nodata -9999.0.
Both carry the local engineering CRS "ReefMapGS tag frame" (metre axes x east, y north).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stages.products.rasters import LOCAL_CRS_WKT, NODATA   # the products' nodata and tag-frame CRS
from storage.errors import SimulationError


@dataclass(frozen=True)
class TruthRasters:
    height_m: np.ndarray      # [H, W] float32 z [m] in the tag frame, NaN off the scene
    albedo: np.ndarray        # [H, W, 3] float32 linear reflectance, NaN off the scene
    transform: tuple          # GDAL 6-tuple (x0, gsd, 0, y1, 0, -gsd)
    gsd_m: float              # [m]


def _planar_tag_pose(T_world_tag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T_world_tag, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise SimulationError(f"truth rasters: T_world_tag must be a finite 4x4, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or abs(R[2, 2] - 1.0) > 1e-6:
        raise SimulationError("truth rasters: the tag's z axis must be the world's z (a flat tag; "
                              f"T_world_tag rotation {R.round(6).tolist()}); a tilted tag frame has no heightfield")
    return R[:2, :2], T[:3, 3]


def tag_frame_rasters(height_m: np.ndarray, albedo: np.ndarray, extent_m: float, texel_m: float,
                      T_world_tag: np.ndarray, tag_rgba: np.ndarray | None = None,
                      tag_extent_m: float = 0.0) -> TruthRasters:
    """Resample the scene (world grid: sample (i, j) at x = -E + j·texel, y = -E + i·texel; see
    ``scene.py``) onto the north-up tag-frame grid (module doc), bilinear (cv2.remap)."""
    R2, t = _planar_tag_pose(T_world_tag)
    n = height_m.shape[0]
    E, tx = float(extent_m), float(texel_m)
    c = -E + tx * np.arange(n, dtype=np.float64)          # cell centres along x (cols) and y (rows)
    Xt, Yt = np.meshgrid(c, c[::-1])                       # row 0 at the largest y
    Xw = R2[0, 0] * Xt + R2[0, 1] * Yt + t[0]
    Yw = R2[1, 0] * Xt + R2[1, 1] * Yt + t[1]
    u = ((Xw + E) / tx).astype(np.float32)
    v = ((Yw + E) / tx).astype(np.float32)
    # replicate at the border (a NaN border would leak into the last row/column through a zero
    # bilinear weight), then blank what lies off the scene grid
    off = ~((u >= -1e-3) & (u <= n - 1 + 1e-3) & (v >= -1e-3) & (v <= n - 1 + 1e-3))
    h = cv2.remap(height_m.astype(np.float32), u, v, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE) - np.float32(t[2])
    alb = cv2.remap(albedo.astype(np.float32), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if tag_rgba is not None and tag_extent_m > 0:        # the tag as render.shade composites it
        M, th = tag_rgba.shape[0], float(tag_extent_m)
        tu = ((Xw + th) / (2 * th) * M - 0.5).astype(np.float32)
        tv = ((th - Yw) / (2 * th) * M - 0.5).astype(np.float32)   # bitmap top = +y
        tag = cv2.remap(tag_rgba.astype(np.float32), tu, tv, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        alb = alb * (1 - tag[..., 3:]) + tag[..., :3]
    h[off] = np.nan
    alb[off] = np.nan
    x0, y1 = -E - tx / 2, E + tx / 2
    return TruthRasters(h.astype(np.float32), alb.astype(np.float32), (x0, tx, 0.0, y1, 0.0, -tx), tx)


def write_truth_rasters(truth_dir: Path, r: TruthRasters) -> list[Path]:
    """truth/heightfield.tif and truth/albedo.tif (tiled, DEFLATE with the floating-point predictor)."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.transform import Affine

    truth_dir = Path(truth_dir)
    crs = CRS.from_wkt(LOCAL_CRS_WKT)
    tf = Affine.from_gdal(*r.transform)
    H, W = r.height_m.shape
    opts = dict(driver="GTiff", width=W, height=H, dtype="float32", crs=crs, transform=tf, nodata=NODATA,
                tiled=True, blockxsize=256, blockysize=256, compress="deflate", predictor=3)
    out = []
    for name, bands, desc in (("heightfield.tif", r.height_m[None], ("z_m",)),
                              ("albedo.tif", np.moveaxis(r.albedo, -1, 0), ("red", "green", "blue"))):
        data = np.where(np.isfinite(bands), bands, np.float32(NODATA)).astype(np.float32)
        p = truth_dir / name
        with rasterio.open(p, "w", count=len(bands), **opts) as ds:
            ds.write(data)
            for k, d in enumerate(desc, 1):
                ds.set_band_description(k, d)
            ds.update_tags(frame="ReefMapGS tag frame (x, y [m] at the tag, z up)",
                           content=("seafloor height z [m]" if name == "heightfield.tif"
                                    else "linear sRGB reflectance incl. baked shading and the tag"))
        out.append(p)
    return out
