"""Reef products from the Gaussian map: orthomosaic, DEM, rugosity (pure functions)."""
