"""Bags: episodes to ROS 1 / ROS 2 bags, any bag back to grids, Velodyne packet decoding."""
from gapperc.bags.types import BagError, typestore
from gapperc.bags.writer import STORAGES, BagWriter

__all__ = ["STORAGES", "BagError", "BagWriter", "typestore"]
