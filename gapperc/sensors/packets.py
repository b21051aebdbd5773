"""A revolution as the Velodyne sends it: 1206-byte data packets of twelve 100-byte blocks.

Each block is a flag (the bank of 32 lasers it holds), the puck's azimuth at its first firing
(0.01°, clockwise) and 32 channels of distance (the model's ``distance_resolution_m``) and
reflectivity; then a 4-byte stamp (µs past the hour), the return mode and the product id (an
HDL-64E sends a status byte pair there instead). Lasers fill the blocks cycle by cycle in laser-id
order: a 16-laser puck puts two cycles in a block, a 32-laser one a cycle, an HDL-64E a cycle in
an upper and a lower block, a VLS-128 a cycle in four banks. Single returns only.
"""
from __future__ import annotations

import numpy as np

from gapperc.errors import SensorError
from gapperc.sensors.models import BLOCK_FLAGS, HDL64E_STATUS_TYPES, LidarModel
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan

_CHANNEL = np.dtype([("distance", "<u2"), ("reflectivity", "u1")])
_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("channels", _CHANNEL, 32)])
PACKET_DTYPE = np.dtype([("blocks", _BLOCK, 12), ("stamp_us", "<u4"), ("mode", "u1"), ("product", "u1")])
"""One data packet, 1206 bytes."""
MODE_BYTES = {"strongest": 0x37, "last": 0x38}
STATUS_CYCLE = 16
"""Packets per HDL-64E status cycle: the status types, then calibration bytes (zero here)."""


def firing_cells(model: LidarModel, scan: Scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each return of ``scan`` sits in the firing sequence: cycle index from the revolution's
    start (n,), laser id (n,), and its range from the laser's own origin (n,) m (what the sensor
    measures)."""
    p = scan.points
    laser = model.laser_of_ring[p["ring"].astype(np.int64) % model.lasers]
    cycle = np.rint((p["time"].astype(np.float64) - model.firing_offset_s[laser]) / model.cycle_s).astype(np.int64)
    z = p["z"].astype(np.float64) - model.vertical_offset_m[laser]
    rng = np.sqrt(p["x"].astype(np.float64) ** 2 + p["y"].astype(np.float64) ** 2 + z ** 2)
    return cycle, laser, rng


def revolution_packets(model: LidarModel, scan: Scan, sensor: SensorConfig,
                       return_mode: str = "strongest") -> tuple[np.ndarray, np.ndarray]:
    """The data packets (P, 1206) uint8 of one simulated revolution and their stamps (P,) s: each
    packet stamped when its first cycle starts (plus the model's ``packet_delay_s``)."""
    if return_mode not in MODE_BYTES:
        raise SensorError(f"packets are written for single returns ({', '.join(MODE_BYTES)}), not {return_mode!r}")
    L, cpp = model.lasers, model.cycles_per_packet
    cycle, laser, rng = firing_cells(model, scan)
    nr = scan.no_return
    last = max(int(cycle.max(initial=-1)), int(np.rint(nr["time"].max(initial=0.0) / model.cycle_s)))
    n_packets = max(1, -(-(last + 1) // cpp))
    if len(cycle) and (cycle.min() < 0):
        raise SensorError("a return fired before its revolution started")
    dist = np.zeros((n_packets * cpp, L), np.uint16)
    refl = np.zeros((n_packets * cpp, L), np.uint8)
    cell = cycle * L + laser
    if len(np.unique(cell)) != len(cell):
        raise SensorError("two returns of one firing: packets are written for single returns")
    dist.reshape(-1)[cell] = np.clip(np.rint(rng / model.distance_resolution_m), 1, 65535).astype(np.uint16)
    refl.reshape(-1)[cell] = np.clip(np.rint(scan.points["intensity"]), 0, 255).astype(np.uint8)
    pk = np.zeros(n_packets, PACKET_DTYPE)
    blocks = pk["blocks"]
    blocks["channels"]["distance"] = dist.reshape(n_packets, 12, 32)
    blocks["channels"]["reflectivity"] = refl.reshape(n_packets, 12, 32)
    block_cycle = (np.arange(n_packets)[:, None] * cpp * L + np.arange(12) * 32) // L  # each block's first firing
    az = (-np.rad2deg(sensor.puck_azimuth(block_cycle * model.cycle_s))) % 360.0
    blocks["azimuth"] = np.rint(az * 100).astype(np.int64) % 36000
    blocks["flag"] = np.asarray(BLOCK_FLAGS, np.uint16)[np.arange(12) % model.banks]
    stamps = scan.stamp + np.arange(n_packets) * cpp * model.cycle_s + model.packet_delay_s
    pk["stamp_us"] = (np.round(stamps * 1e6).astype(np.int64) % 3_600_000_000).astype(np.uint32)
    if model.factory_id is not None:
        pk["mode"], pk["product"] = MODE_BYTES[return_mode], model.factory_id
    elif not model.name.endswith("S1"):  # the S2 and S3 cycle through their status types
        types = HDL64E_STATUS_TYPES if model.name.endswith("S3") else HDL64E_STATUS_TYPES[:-1]
        cycle_types = np.zeros(STATUS_CYCLE, np.uint8)
        cycle_types[:len(types)] = np.frombuffer(types, np.uint8)
        pk["mode"] = cycle_types[np.arange(n_packets) % STATUS_CYCLE]
    return pk.view(np.uint8).reshape(n_packets, PACKET_DTYPE.itemsize), stamps
