"""The robot's fixed facts (BIA5 Titan ATR), shared by every stage. SI units."""
from __future__ import annotations

LENGTH_M = 1.40
"""Body length along x."""
WIDTH_M = 0.78
"""Body width along y."""
HEIGHT_M = 0.50
"""Body (tracks and hull) height above ground."""
TOP_M = 0.95
"""Highest point of robot plus payload (the lidar gimbal); obstacles above this are ignored."""
MASS_KG = 90.0
MARKER_REACH_M = 0.5
"""Reaching a marker means coming within this distance of it."""
