"""The Velodyne models gapperc simulates and decodes: laser tables, firing timing, and detection of
the model a recording came from (the packets' factory byte, or a cloud's rings and elevations).

Tables from the user manuals (VLP-16 rev. E table 9-1; VLP-32C rev. B tables 9-1/9-2; HDL-32E
rev. J appendix); the tests hold them against velodyne-decoder's bundled calibrations.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from gapperc.errors import SensorError
from gapperc.sensors import vlp16


@dataclass(frozen=True, eq=False)
class LidarModel:
    """One spinning Velodyne: per laser id (in the packet's channel order) its elevation, azimuth
    offset and origin offset, and when in a firing cycle it fires."""

    name: str
    decoder_model: str
    """The ``velodyne_decoder.Model`` member that decodes its packets."""
    factory_id: int
    """Byte 1205 of every data packet (the product id)."""
    elevation_deg: np.ndarray      # (L,) vertical angle of each laser id
    azimuth_offset_deg: np.ndarray  # (L,) added to the puck azimuth (the calibration's rot_correction)
    vertical_offset_m: np.ndarray  # (L,) laser origin along the sensor's z axis
    firing_slot: np.ndarray        # (L,) int, the slot in a cycle at which the laser fires
    slot_s: float
    """Time between firing slots, s."""
    cycle_s: float
    """One firing cycle of every laser, recharge included, s."""

    @property
    def lasers(self) -> int:
        return len(self.elevation_deg)

    @cached_property
    def ring(self) -> np.ndarray:
        """(L,) uint16 ROS driver ring of each laser id: 0 is the lowest beam."""
        return np.argsort(np.argsort(self.elevation_deg, kind="stable"), kind="stable").astype(np.uint16)

    @cached_property
    def laser_of_ring(self) -> np.ndarray:
        """(L,) int laser id of each ring."""
        return np.argsort(self.ring)

    def firing_times(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Every firing in [t0, t1): times (K,) float64 s and laser ids (K,) int, cycle by cycle in
        laser-id order. Cycles are aligned to multiples of ``cycle_s`` from time 0."""
        c0, c1 = int(np.ceil(t0 / self.cycle_s - 1e-9)), int(np.ceil(t1 / self.cycle_s - 1e-9))
        cycles = np.arange(c0, c1, dtype=np.float64)
        t = (cycles[:, None] * self.cycle_s + self.firing_slot * self.slot_s).reshape(-1)
        return t, np.tile(np.arange(self.lasers), len(cycles))

    def azimuth_step_deg(self, rpm: float) -> float:
        """Azimuth advanced per firing cycle, degrees."""
        return rpm / 60.0 * 360.0 * self.cycle_s


def _deg(*v) -> np.ndarray:
    return np.array(v, np.float64)


MODELS: dict[str, LidarModel] = {m.name: m for m in (
    LidarModel("VLP-16", "VLP16", 0x22, vlp16.ELEVATION_DEG, np.zeros(16), vlp16.VERTICAL_OFFSET_M,
               np.arange(16), vlp16.FIRING_DT_S, vlp16.CYCLE_S),
    LidarModel("VLP-32C", "VLP32C", 0x28,
               _deg(-25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333,
                    1.333, 0.667, -4, -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3, 7, 4.667,
                    -2.333, -2, 15, 10.333, -1.333),
               _deg(-1.4, 4.2, -1.4, 1.4, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -4.2, 1.4,
                    -1.4, 4.2, -1.4, 4.2, -4.2, 1.4, -1.4, 1.4, -1.4, 1.4, -1.4, 4.2, -4.2, 1.4, -1.4, 1.4),
               np.zeros(32), np.arange(32) // 2, 2.304e-6, 55.296e-6),
    LidarModel("HDL-32E", "HDL32E", 0x21,
               _deg(-30.67, -9.33, -29.33, -8.0, -28.0, -6.67, -26.67, -5.33, -25.33, -4.0, -24.0, -2.67, -22.67,
                    -1.33, -21.33, 0.0, -20.0, 1.33, -18.67, 2.67, -17.33, 4.0, -16.0, 5.33, -14.67, 6.67, -13.33,
                    8.0, -12.0, 9.33, -10.67, 10.67),
               np.zeros(32), np.zeros(32), np.arange(32), 1.152e-6, 46.08e-6),
)}
"""Every model gapperc knows, by name."""

FACTORY_NAMES = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res", 0x28: "VLP-32C", 0x31: "Velarray",
                 0xA1: "VLS-128"}
"""Product ids of the packet's factory byte (VLP-16 manual, 9.3.1.3), known or not to the table."""
RETURN_MODE_BYTES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}
PACKET_SIZE = 1206


def lidar_model(name: str) -> LidarModel:
    """The model called ``name`` (``VLP16`` and ``vlp-16`` are accepted too)."""
    key = {k.replace("-", "").lower(): k for k in MODELS}.get(str(name).replace("-", "").lower())
    if key is None:
        raise SensorError(f"unknown lidar model {name!r}; gapperc knows {', '.join(MODELS)}")
    return MODELS[key]


def detect_from_packet(packet: bytes) -> tuple[LidarModel, str]:
    """The model and return mode a raw 1206-byte data packet was sent by, from its factory bytes."""
    if len(packet) != PACKET_SIZE:
        raise SensorError(f"Velodyne packet of {len(packet)} bytes, expected {PACKET_SIZE}")
    mode_byte, product = packet[1204], packet[1205]
    for m in MODELS.values():
        if m.factory_id == product:
            return m, RETURN_MODE_BYTES.get(mode_byte, "strongest")
    known = FACTORY_NAMES.get(product, "an unknown product")
    raise SensorError(f"unknown lidar model: packets carry product id 0x{product:02x} ({known}); "
                      f"gapperc's sensor table has {', '.join(MODELS)}")


def detect_from_cloud(xyz: np.ndarray, ring: np.ndarray) -> LidarModel:
    """The model a cloud (n, 3) m in the sensor frame with its rings (n,) came from: the ring count,
    then (for 32 rings) the lowest ring's elevation, which tells VLP-32C (-25°) from HDL-32E (-30.7°)."""
    n_rings = int(ring.max()) + 1 if len(ring) else 0
    candidates = [m for m in MODELS.values() if m.lasers == n_rings]
    if not candidates:
        raise SensorError(f"unknown lidar model: the cloud has {n_rings} rings; gapperc's sensor table has "
                          + ", ".join(f"{m.name} ({m.lasers})" for m in MODELS.values()))
    if len(candidates) == 1:
        return candidates[0]
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    seen = np.array([np.median(el[ring == r]) if np.any(ring == r) else np.nan for r in range(n_rings)])
    errors = [np.nanmean(np.abs(seen - np.sort(m.elevation_deg))) for m in candidates]
    return candidates[int(np.argmin(errors))]
