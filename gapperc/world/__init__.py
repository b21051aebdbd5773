"""Procedural doorway worlds as triangle meshes, their metadata, and world files."""
from gapperc.world.doorway import DoorwayConfig, make_doorway
from gapperc.world.io import load_world, load_world_set, load_worlds, save_world, save_world_set, world_files
from gapperc.world.measure import measure_width
from gapperc.world.sets import SETS, make_world_set, world_set
from gapperc.world.world import DOOR_TYPES, DoorwayMeta, Part, World

__all__ = [
    "DOOR_TYPES", "SETS", "DoorwayConfig", "DoorwayMeta", "Part", "World", "load_world", "load_world_set",
    "load_worlds", "make_doorway", "make_world_set", "measure_width", "save_world", "save_world_set", "world_files",
    "world_set",
]
