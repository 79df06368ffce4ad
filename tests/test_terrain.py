"""stages.products.terrain on analytic surfaces: planes, a sinusoid, holes."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from stages.products.terrain import rugosity, slope_deg, surface_area_ratio


def _grid(h: int, w: int, gsd: float) -> tuple[np.ndarray, np.ndarray]:
    x = (np.arange(w) + 0.5) * gsd
    y = -(np.arange(h) + 0.5) * gsd          # north-up: y falls with the row
    return np.meshgrid(x, y)


@pytest.mark.parametrize("theta_deg", [0.0, 10.0, 35.0])
def test_tilted_plane_along_x(theta_deg: float) -> None:
    gsd = 0.05
    X, Y = _grid(60, 80, gsd)
    dem = np.tan(math.radians(theta_deg)) * X
    s = slope_deg(dem, gsd)
    assert np.allclose(s, theta_deg, atol=1e-4)
    grid, site = rugosity(dem, gsd, cell_m=1.0)
    ratio_x = 1.0 / math.cos(math.radians(theta_deg))
    # the chain along the slope is 1/cos(theta) longer, across it flat: the x/y mean
    assert site == pytest.approx((ratio_x + 1.0) / 2.0, rel=1e-9)
    assert grid.shape == (3, 4)
    assert np.allclose(grid, (ratio_x + 1.0) / 2.0, rtol=1e-6)
    assert surface_area_ratio(dem, gsd) == pytest.approx(ratio_x, rel=1e-9)


def test_tilted_plane_along_y_and_diagonal() -> None:
    gsd = 0.1
    X, Y = _grid(40, 40, gsd)
    t = math.radians(20.0)
    dem = np.tan(t) * Y
    _, site = rugosity(dem, gsd, cell_m=1.0)
    assert site == pytest.approx((1.0 + 1.0 / math.cos(t)) / 2.0, rel=1e-9)
    assert np.allclose(slope_deg(dem, gsd), 20.0, atol=1e-4)
    # a plane falling along the diagonal: slope from the gradient's norm, area ratio 1/cos
    dem2 = 0.3 * X + 0.4 * Y
    assert np.allclose(slope_deg(dem2, gsd), math.degrees(math.atan(0.5)), atol=1e-4)
    assert surface_area_ratio(dem2, gsd) == pytest.approx(math.sqrt(1 + 0.25), rel=1e-9)


def test_sinusoid_arc_length_ratio() -> None:
    """z = a sin(2 pi x / L): the chain ratio along x is the arc length over L, across 1."""
    a, L, gsd = 0.1, 1.0, 0.005
    X, _ = _grid(20, 400, gsd)            # 2 m along x: two whole periods
    dem = a * np.sin(2 * np.pi * X / L)
    k = 2 * np.pi / L
    arc, _ = quad(lambda x: math.sqrt(1.0 + (a * k * math.cos(k * x)) ** 2), 0.0, L)
    _, site = rugosity(dem, gsd, cell_m=1.0)
    ratio_x = 2.0 * site - 1.0
    # the polyline of chords through the samples is a little shorter than the arc
    assert ratio_x == pytest.approx(arc / L, rel=1e-3)
    assert ratio_x < arc / L
    assert ratio_x > 1.05                  # not a flat answer


def test_nan_holes() -> None:
    gsd = 0.1
    X, _ = _grid(20, 20, gsd)
    t = math.radians(30.0)
    dem = np.tan(t) * X
    dem[5:8, 5:8] = np.nan
    s = slope_deg(dem, gsd)
    assert np.isnan(s[5:8, 5:8]).all()
    # next to the hole a one-sided difference keeps the exact slope
    assert np.allclose(s[np.isfinite(dem)], 30.0, atol=1e-4)
    grid, site = rugosity(dem, gsd, cell_m=1.0)
    assert grid.shape == (2, 2)
    assert site == pytest.approx((1.0 / math.cos(t) + 1.0) / 2.0, rel=1e-9)
    assert surface_area_ratio(dem, gsd) == pytest.approx(1.0 / math.cos(t), rel=1e-9)


def test_cells_below_min_valid_are_nan() -> None:
    gsd = 0.25
    dem = np.zeros((8, 8))
    dem[:4, :4] = np.nan                  # the top-left 1 m cell has no height
    dem[4:, 4:6] = np.nan                 # the bottom-right cell is half empty
    grid, site = rugosity(dem, gsd, cell_m=1.0, min_valid=0.6)
    assert grid.shape == (2, 2)
    assert np.isnan(grid[0, 0]) and np.isnan(grid[1, 1])
    assert grid[0, 1] == pytest.approx(1.0) and grid[1, 0] == pytest.approx(1.0)
    grid2, _ = rugosity(dem, gsd, cell_m=1.0, min_valid=0.5)
    assert grid2[1, 1] == pytest.approx(1.0)
    assert site == pytest.approx(1.0)


def test_partial_edge_cells_and_all_nan() -> None:
    grid, _ = rugosity(np.zeros((10, 25)), 0.1, cell_m=1.0)
    assert grid.shape == (1, 3)            # ceil(1.0/1.0), ceil(2.5/1.0)
    empty = np.full((6, 6), np.nan)
    g, site = rugosity(empty, 0.1, 0.3)
    assert np.isnan(g).all() and math.isnan(site)
    assert math.isnan(surface_area_ratio(empty, 0.1))
    assert np.isnan(slope_deg(empty, 0.1)).all()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="gsd_m"):
        slope_deg(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="2-D"):
        rugosity(np.zeros(5), 0.1, 1.0)
    with pytest.raises(ValueError, match="cell_m"):
        rugosity(np.zeros((3, 3)), 0.1, -1.0)
