"""What the estimators see of a ground point: image observations and their rays, tie points,
ground control points, and the terrain (DEM rasters, and the DEM as a height measurement)."""
