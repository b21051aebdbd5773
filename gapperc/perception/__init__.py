"""Perception: robot-centric crops, ground-truth grids, lidar fusion and grid metrics."""
from gapperc.perception.crop import GRID_RES, GRID_SIZE, Raster, crop
from gapperc.perception.ground_truth import ground_truth_grids, rasterize, world_raster

__all__ = ["GRID_RES", "GRID_SIZE", "Raster", "crop", "ground_truth_grids", "rasterize", "world_raster"]
