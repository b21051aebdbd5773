"""The bounds of the values gapperc accepts, shared by every stage: past them the compiled kernels'
grid indices overflow, so values are refused where they enter (sidecars, trajectories, bags)."""
from __future__ import annotations

MAX_COORD_M = 1e6
"""Largest |x|, |y|, |z| of a pose or a mesh vertex, m (no robot drives 1000 km off its origin)."""
MAX_TIME_S = 1e11
"""Largest |t| of a timestamp, s (epoch stamps are about 1.8e9)."""
MAX_SCAN_S = 10.0
"""Largest |time| of a point from its scan's stamp, s (a revolution lasts 0.05-0.2 s): a point
timed outside it is rejected like a non-finite one."""
MAX_BAG_SPAN_S = 86400.0
"""How far a message's stamp may lie from the median stamp of its topic, s: one further off is a
damaged stamp, skipped."""
MAX_POINT_RANGE_M = 1000.0
"""Farthest |x|, |y|, |z| of a lidar return in its sensor frame, m (a VLP-16 reaches 100 m, the
longest-ranged lidars some 500 m): a point farther off is damaged, rejected like a non-finite one."""
