"""gapperc: occupancy-map perception and datasets for robots that must pass narrow gaps."""
__version__ = "0.1.0"
