"""Perception: robot-centric crops, ground-truth grids, lidar fusion and grid metrics."""
from gapperc.grid import FREE, GRID_RES, GRID_SIZE, OCCUPIED, UNKNOWN
from gapperc.perception.crop import Raster, crop
from gapperc.perception.ground_truth import ground_truth_grids, rasterize, world_raster
from gapperc.perception.mapper import PerceptionConfig, PerceptionStack

__all__ = ["FREE", "GRID_RES", "GRID_SIZE", "OCCUPIED", "UNKNOWN", "PerceptionConfig", "PerceptionStack", "Raster",
           "crop", "ground_truth_grids", "rasterize", "world_raster"]
