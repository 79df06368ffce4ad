"""The products as cloud-optimised GeoTIFFs (rasterio / GDAL), in the tag frame and in UTM.

- **Local CRS.** The tag frame (x, y in metres, z up) is written as an engineering CRS
  (WKT1 ``LOCAL_CS["ReefMapGS tag frame", ...]``, metre axes x = east-like, y = north-like):
  QGIS and GDAL read it as a planar, unitless-datum metric CRS, so distances and areas measured
  on the layers are metres in the tag frame.
- **COG.** Each raster is built in memory and copied with GDAL's COG driver (GDAL >= 3.1,
  gdal.org/drivers/raster/cog.html): 256 px tiles, DEFLATE, overviews by halving until one tile
  (``OVERVIEWS=AUTO``), averaged ignoring nodata. The files hold no date or host: the same
  arrays give the same bytes.
- **UTM.** With the tag's latitude / longitude (WGS 84) and the heading of the tag frame's +x axis
  (degrees clockwise from true north), :func:`utm_frame` finds the UTM zone (zone from the
  longitude, with the Norway 32V and Svalbard 31X-37X exceptions; EPSG 326zz north of the
  equator, 327zz south; Snyder 1987, "Map projections: a working manual", USGS PP 1395, Sec. 8),
  and the similarity from the tag frame to that zone's grid: the grid azimuth of +x (the heading plus
  the grid azimuth of true north, i.e. less the meridian convergence) and the point scale factor,
  both measured by projecting a 1 µrad step north along the meridian with GDAL/PROJ (UTM is
  conformal, so one angle and one scale hold in every direction). :func:`write_utm`
  resamples each raster onto a north-up UTM grid of the same cell size (rasterio.warp.reproject,
  bilinear; nearest for nothing else). Heights stay heights above the tag (no vertical datum).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from storage.errors import StageError

logger = logging.getLogger(__name__)

NODATA = -9999.0
LOCAL_CRS_NAME = "ReefMapGS tag frame"
LOCAL_CRS_WKT = (f'LOCAL_CS["{LOCAL_CRS_NAME}",LOCAL_DATUM["ReefMapGS AprilTag",32767],'
                 'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["x",EAST],AXIS["y",NORTH]]')
COG_OPTIONS = {"COMPRESS": "DEFLATE", "BLOCKSIZE": "256", "OVERVIEWS": "AUTO", "OVERVIEW_RESAMPLING": "AVERAGE",
               "NUM_THREADS": "1"}


def write_cog(path: Path, bands: np.ndarray,  # [B, H, W] or [H, W]
              transform: tuple, crs_wkt: str, nodata: Optional[float],
              description: str = "", band_names: tuple[str, ...] = ()) -> None:
    """One array as a cloud-optimised GeoTIFF (module docstring). ``transform`` is a GDAL
    geotransform (x0, dx, rx, y1, ry, dy); float bands carry NaN as ``nodata``."""
    import rasterio
    import rasterio.shutil
    from rasterio.crs import CRS
    from rasterio.io import MemoryFile
    from rasterio.transform import Affine

    a = np.asarray(bands)
    if a.ndim == 2:
        a = a[None]
    if nodata is not None and np.issubdtype(a.dtype, np.floating):
        a = np.where(np.isfinite(a), a, nodata).astype(a.dtype)
    profile = {"driver": "GTiff", "width": a.shape[2], "height": a.shape[1], "count": a.shape[0],
               "dtype": a.dtype.name, "crs": CRS.from_wkt(crs_wkt), "transform": Affine.from_gdal(*transform),
               "nodata": nodata}
    if a.shape[0] == 4 and a.dtype == np.uint8:
        profile["photometric"] = "RGB"
    with MemoryFile() as mf:
        with mf.open(**profile) as ds:
            if a.shape[0] == 4 and a.dtype == np.uint8:   # band 4 is alpha (set before any pixel is written)
                from rasterio.enums import ColorInterp

                ds.colorinterp = (ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha)
            ds.write(a)
            for i, n in enumerate(band_names, 1):
                ds.set_band_description(i, n)
            if description:
                ds.update_tags(DESCRIPTION=description)
            rasterio.shutil.copy(ds, str(path), driver="COG", **COG_OPTIONS)


class UtmFrame(NamedTuple):
    epsg: int                     # EPSG code of the UTM zone (326zz / 327zz)
    zone: str                     # e.g. "55S" (number and hemisphere)
    easting_m: float              # [m] the tag's UTM easting
    northing_m: float             # [m] the tag's UTM northing
    grid_azimuth_deg: float       # [deg] the tag frame's +x, clockwise from grid north
    scale: float                  # point scale factor at the tag (grid m per ground m)

    def transform_of(self, local: tuple) -> tuple:
        """The GDAL geotransform in UTM of a raster whose geotransform in the tag frame is ``local``."""
        a = math.radians(self.grid_azimuth_deg)
        ex = np.array([math.sin(a), math.cos(a)]) * self.scale       # +x in (E, N)
        ey = np.array([-math.cos(a), math.sin(a)]) * self.scale      # +y: +x turned 90 deg counter-clockwise
        x0, dx, rx, y1, ry, dy = local
        E = lambda x, y: (self.easting_m + x * ex[0] + y * ey[0], self.northing_m + x * ex[1] + y * ey[1])  # noqa: E731
        e0, n0 = E(x0, y1)
        # column step (dx, ry) and row step (rx, dy) of the local transform, mapped
        ce, cn = dx * ex + ry * ey
        re_, rn = rx * ex + dy * ey
        return (e0, float(ce), float(re_), n0, float(cn), float(rn))


def utm_zone(latitude_deg: float, longitude_deg: float) -> tuple[int, bool]:
    """(zone number 1..60, north) of a WGS 84 position, with the Norway / Svalbard exceptions."""
    if not (-80.0 <= latitude_deg <= 84.0):
        raise StageError(f"survey.yaml tag.latitude_deg = {latitude_deg}: UTM covers 80 S to 84 N only "
                         "(polar sites need UPS, which products does not write); remove tag.latitude_deg to "
                         "write the tag-frame rasters only")
    lon = ((longitude_deg + 180.0) % 360.0) - 180.0
    zone = int((lon + 180.0) // 6.0) + 1
    if 56.0 <= latitude_deg < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= latitude_deg <= 84.0 and lon >= 0.0:
        for lo, hi, z in ((0.0, 9.0, 31), (9.0, 21.0, 33), (21.0, 33.0, 35), (33.0, 42.0, 37)):
            if lo <= lon < hi:
                zone = z
    return min(zone, 60), latitude_deg >= 0.0


def utm_frame(latitude_deg: float, longitude_deg: float, heading_deg: float = 90.0) -> UtmFrame:
    """The tag's UTM zone and the tag frame's pose in it (module docstring). ``heading_deg``: the
    azimuth of the tag frame's +x axis, clockwise from true north (90 = +x east, +y north)."""
    from rasterio.warp import transform as warp

    zone, north = utm_zone(latitude_deg, longitude_deg)
    epsg = (32600 if north else 32700) + zone
    d = 1e-6   # [rad] a step north along the meridian
    lat1 = latitude_deg + math.degrees(d)
    es, ns = warp("EPSG:4326", f"EPSG:{epsg}", [longitude_deg, longitude_deg], [latitude_deg, lat1])
    e0, n0 = float(es[0]), float(ns[0])
    # WGS 84 radius of curvature in the meridian, M = a (1 - e^2) / (1 - e^2 sin^2 phi)^(3/2) (Snyder 1987 eq. 4-18)
    a_m, f = 6378137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)
    phi = math.radians(latitude_deg + 0.5 * math.degrees(d))
    ground = a_m * (1.0 - e2) / (1.0 - e2 * math.sin(phi) ** 2) ** 1.5 * d   # [m] the step's length
    de, dn = float(es[1]) - e0, float(ns[1]) - n0
    north_az = math.degrees(math.atan2(de, dn))   # grid azimuth of true north (minus the meridian convergence)
    scale = math.hypot(de, dn) / ground            # the projection is conformal: one scale in every direction
    az = (heading_deg + north_az) % 360.0
    return UtmFrame(epsg, f"{zone}{'N' if north else 'S'}", float(e0), float(n0), az, scale)


def write_utm(src: Path, dst: Path, utm: UtmFrame, resampling: str = "bilinear") -> None:
    """``src`` (a tag-frame COG of this module) resampled onto a north-up grid of ``utm``'s zone,
    same cell size (grid metres), written as a COG at ``dst``."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.enums import Resampling
    from rasterio.transform import Affine
    from rasterio.warp import reproject

    with rasterio.open(src) as s:
        a = s.read()
        local = s.transform.to_gdal()
        nodata = s.nodata
        names = tuple(d or "" for d in s.descriptions) if any(s.descriptions) else ()
        desc = s.tags().get("DESCRIPTION", "")
    t = utm.transform_of(local)
    src_aff = Affine.from_gdal(*t)
    h, w = a.shape[1:]
    corners = np.array([(t[0] + c * t[1] + r * t[2], t[3] + c * t[4] + r * t[5])
                        for c, r in ((0, 0), (w, 0), (0, h), (w, h))])
    cell = abs(local[1]) * utm.scale
    e0, e1 = math.floor(corners[:, 0].min() / cell) * cell, math.ceil(corners[:, 0].max() / cell) * cell
    n0, n1 = math.floor(corners[:, 1].min() / cell) * cell, math.ceil(corners[:, 1].max() / cell) * cell
    W, H = int(round((e1 - e0) / cell)), int(round((n1 - n0) / cell))
    dst_t = (e0, cell, 0.0, n1, 0.0, -cell)
    crs = CRS.from_epsg(utm.epsg)
    fill = nodata if nodata is not None else 0
    out = np.full((a.shape[0], H, W), fill, a.dtype)
    reproject(a, out, src_transform=src_aff, src_crs=crs, src_nodata=nodata, dst_transform=Affine.from_gdal(*dst_t),
              dst_crs=crs, dst_nodata=nodata, resampling=getattr(Resampling, resampling), num_threads=1)
    write_cog(dst, out, dst_t, crs.to_wkt(), nodata, desc, names)
