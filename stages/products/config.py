"""The ``products`` section: the reef products made from the final map (stages/products)."""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field

from storage.config_base import Section


class ProductsSection(Section):
    """Orthomosaic, DEM, slope and rugosity rendered from the final Gaussian map (stage products)."""

    enabled: bool = True                                  # plan the products and evaluate_products stages
    gsd_m: Optional[float] = Field(None, gt=0, le=10.0)   # [m] cell of every raster; null = the survey's mean ground pixel size (camera height above the map / fx of the images the map was trained on)
    min_coverage: float = Field(0.5, gt=0, le=1.0)        # DEM (and slope, rugosity) nodata where the map's accumulated opacity straight down is below this
    rugosity_cell_m: float = Field(1.0, gt=0, le=1000.0)  # [m] cell of the chain-and-tape rugosity grid
    max_pixels: int = Field(100_000_000, ge=1, le=10**12)  # refuse (before any work) a grid of more cells than this (about 32 B each in memory)
    backend: Literal["auto", "cpu", "reference"] = "auto"  # rasteriser: cpu (C++ kernels), reference (pure PyTorch, slow), auto = cpu when it builds
    utm: bool = True                                      # also write utm/*.tif when survey.yaml gives tag.latitude_deg / tag.longitude_deg
