"""The Velodyne models gapperc simulates and decodes: laser tables, firing timing, packet layout,
and detection of the model a recording came from (the packets' factory bytes, or a cloud's rings
and elevations).

Angles of the VLP-16, VLP-32C and HDL-32E from the user manuals (VLP-16 rev. E table 9-1; VLP-32C
rev. B tables 9-1/9-2; HDL-32E rev. J appendix), held by the tests against velodyne-decoder's
calibrations; the other models' tables are those calibrations (``laser_tables.json``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from gapperc.errors import SensorError
from gapperc.sensors import vlp16


BLOCK_FLAGS = (0xEEFF, 0xDDFF, 0xCCFF, 0xBBFF)
"""A data block's first two bytes (little-endian): the bank of 32 lasers it holds (HDL-64E upper and
lower; VLS-128 banks 0-3; one bank on every other model)."""


@dataclass(frozen=True, eq=False)
class LidarModel:
    """One spinning Velodyne: per laser id (in the packet's channel order) its elevation, azimuth
    offset and origin offset, and when in a firing cycle it fires; how its packets are laid out."""

    name: str
    decoder_model: str
    """The ``velodyne_decoder.Model`` member that decodes its packets."""
    factory_id: int | None
    """Byte 1205 of every data packet (the product id); None for the HDL-64E, whose last two bytes
    carry a status stream instead."""
    elevation_deg: np.ndarray      # (L,) vertical angle of each laser id
    azimuth_offset_deg: np.ndarray  # (L,) added to the puck azimuth (the calibration's rot_correction)
    vertical_offset_m: np.ndarray  # (L,) laser origin along the sensor's z axis
    firing_offset_s: np.ndarray    # (L,) when each laser fires in its cycle, s from the cycle's start
    cycle_s: float
    """One firing cycle of every laser, recharge included, s."""
    distance_resolution_m: float = 0.002
    """One unit of a packet's distance field."""
    packet_delay_s: float = 0.0
    """A packet's stamp after the start of its first cycle (the VLS-128 stamps its fourth firing group)."""

    @property
    def lasers(self) -> int:
        return len(self.elevation_deg)

    @property
    def banks(self) -> int:
        """Data blocks of 32 channels one firing cycle fills (a 16-laser puck fills half of one)."""
        return max(1, self.lasers // 32)

    @property
    def cycles_per_packet(self) -> int:
        """Firing cycles one 12-block packet carries (single return)."""
        return 24 if self.lasers == 16 else 12 // self.banks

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
        t = (cycles[:, None] * self.cycle_s + self.firing_offset_s).reshape(-1)
        return t, np.tile(np.arange(self.lasers), len(cycles))

    def azimuth_step_deg(self, rpm: float) -> float:
        """Azimuth advanced per firing cycle, degrees."""
        return rpm / 60.0 * 360.0 * self.cycle_s

    def decoder_calibration(self) -> str:
        """This table as a velodyne-decoder calibration (YAML): what gapperc decodes packets with, so
        that a simulated cloud comes back as it was cast (per-unit corrections are not modelled)."""
        lasers = "".join(f"  - laser_id: {i}\n    rot_correction: {float(np.deg2rad(r))!r}\n"
                         f"    vert_correction: {float(np.deg2rad(v))!r}\n"
                         for i, (v, r) in enumerate(zip(self.elevation_deg, self.azimuth_offset_deg)))
        return f"distance_resolution: {self.distance_resolution_m}\nnum_lasers: {self.lasers}\nlasers:\n{lasers}"


def _deg(*v) -> np.ndarray:
    return np.array(v, np.float64)


TABLES = json.loads((Path(__file__).parent / "laser_tables.json").read_text())["models"]
"""Laser tables of velodyne-decoder's default calibrations, by model (``laser_tables.json``; the
tests hold it against the installed decoder)."""


def _from_decoder(name, decoder_model, factory_id, firing_offset_s, cycle_s, **kw) -> LidarModel:
    t = TABLES[name]
    return LidarModel(name, decoder_model, factory_id, np.array(t["elevation_deg"]), np.array(t["azimuth_offset_deg"]),
                      np.array(t["vertical_offset_m"]), firing_offset_s, cycle_s, **kw)


def _hdl64e_offsets(step_us: float, pattern_us) -> np.ndarray:
    """HDL-64E S2/S3 laser firing table: lasers fire 4 at a time, the upper and lower block alike."""
    j = np.arange(64) % 32
    return (step_us * (j // 4) + np.asarray(pattern_us)[j % 4]) * 1e-6


VLS128_GROUP_S = 2.66666e-6
"""VLS-128: one group of 8 lasers; a sequence is 20 groups (16 firing, 4 idle)."""

MODELS: dict[str, LidarModel] = {m.name: m for m in (
    LidarModel("VLP-16", "VLP16", 0x22, vlp16.ELEVATION_DEG, np.zeros(16), vlp16.VERTICAL_OFFSET_M,
               np.arange(16) * vlp16.FIRING_DT_S, vlp16.CYCLE_S),
    LidarModel("VLP-32C", "VLP32C", 0x28,
               _deg(-25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333,
                    1.333, 0.667, -4, -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3, 7, 4.667,
                    -2.333, -2, 15, 10.333, -1.333),
               _deg(-1.4, 4.2, -1.4, 1.4, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -4.2, 1.4,
                    -1.4, 4.2, -1.4, 4.2, -4.2, 1.4, -1.4, 1.4, -1.4, 1.4, -1.4, 4.2, -4.2, 1.4, -1.4, 1.4),
               np.array(TABLES["VLP-32C"]["vertical_offset_m"]), np.arange(32) // 2 * 2.304e-6, 55.296e-6,
               distance_resolution_m=0.004),
    LidarModel("HDL-32E", "HDL32E", 0x21,
               _deg(-30.67, -9.33, -29.33, -8.0, -28.0, -6.67, -26.67, -5.33, -25.33, -4.0, -24.0, -2.67, -22.67,
                    -1.33, -21.33, 0.0, -20.0, 1.33, -18.67, 2.67, -17.33, 4.0, -16.0, 5.33, -14.67, 6.67, -13.33,
                    8.0, -12.0, 9.33, -10.67, 10.67),
               np.zeros(32), np.array(TABLES["HDL-32E"]["vertical_offset_m"]), np.arange(32) * 1.152e-6, 46.08e-6),
    _from_decoder("Puck Hi-Res", "PuckHiRes", 0x24, np.arange(16) * vlp16.FIRING_DT_S,
                      vlp16.CYCLE_S),
    _from_decoder("VLP-32A", "VLP32A", 0x23, np.arange(32) // 2 * 2.304e-6, 55.296e-6,
                      distance_resolution_m=0.004),
    _from_decoder("VLP-32B", "VLP32B", 0x23, np.arange(32) // 2 * 2.304e-6, 55.296e-6,
                      distance_resolution_m=0.004),
    _from_decoder("HDL-64E S1", "HDL64E_S1", None, np.zeros(64), 48e-6),
    _from_decoder("HDL-64E S2", "HDL64E_S2", None,
                      _hdl64e_offsets(6.0, (0.0, 1.26, 2.46, 3.66)), 48e-6),
    _from_decoder("HDL-64E S3", "HDL64E_S3", None,
                      _hdl64e_offsets(7.2, (0.0, 1.3, 2.5, 3.7)), 57.6e-6),
    _from_decoder("VLS-128", "VLS128", 0xA1,
                      (np.arange(128) // 8 + np.arange(128) // 64 * 2) * VLS128_GROUP_S, 20 * VLS128_GROUP_S,
                      distance_resolution_m=0.004, packet_delay_s=7e-6),
)}
"""Every model gapperc knows, by name. The VLP-16, VLP-32C and HDL-32E angles are the manuals'
(the 32-laser origins velodyne-decoder's); the others are velodyne-decoder's calibrations
(:data:`TABLES`), with the firing timing of its tables (from the manuals; the HDL-64E S1's manual
gives none, so all its lasers fire at once)."""

FACTORY_NAMES = {0x21: "HDL-32E", 0x22: "VLP-16", 0x23: "VLP-32A/B", 0x24: "Puck Hi-Res", 0x28: "VLP-32C",
                 0x31: "Velarray", 0xA1: "VLS-128"}
"""Product ids of the packet's factory byte (VLP-16 manual, 9.3.1.3), known or not to the table."""
AMBIGUOUS = {0x23: ("VLP-32B", "VLP-32A")}
HDL64E = ("HDL-64E S1", "HDL-64E S2", "HDL-64E S3")
"""Product ids shared by several models: the first is assumed unless the user names another."""
HDL64E_STATUS_TYPES = b"HMSDNYGTVW"
"""Status types an HDL-64E S2/S3 cycles through in byte 1204 ('W' only on the S3)."""
RETURN_MODE_BYTES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}
PACKET_SIZE = 1206


def _key(name: str) -> str:
    return "".join(c for c in str(name).lower() if c.isalnum())


def lidar_model(name: str) -> LidarModel:
    """The model called ``name``; case, spaces, hyphens and underscores do not matter (``VLP16``,
    ``vlp-16``, ``hdl64e_s3``)."""
    key = {_key(k): k for k in MODELS}.get(_key(name))
    if key is None:
        raise SensorError(f"unknown lidar model {name!r}; gapperc knows {', '.join(MODELS)}")
    return MODELS[key]


def detect_from_packets(packets, named: str | None = None) -> tuple[LidarModel, str]:
    """The model and return mode raw 1206-byte data packets were sent by: the product id of their
    factory byte, or for an HDL-64E (upper and lower blocks, no product id) its status stream ('W'
    status bytes: S3; other status types: S2; none: S1). Where the packets cannot tell models
    apart (a product id several share, the HDL-64E's variants) the ``named`` one is taken if it is
    among them, else the first of :data:`AMBIGUOUS` or the status stream's guess."""
    packets = [bytes(p) for p in packets]
    for p in packets:
        if len(p) != PACKET_SIZE:
            raise SensorError(f"Velodyne packet of {len(p)} bytes, expected {PACKET_SIZE}")
    first = packets[0]
    mode_byte, product = first[1204], first[1205]
    flags = [int.from_bytes(first[100 * b:100 * b + 2], "little") for b in range(3)]
    if flags == [BLOCK_FLAGS[0], BLOCK_FLAGS[1], BLOCK_FLAGS[0]]:  # upper, lower, upper: an HDL-64E
        if named in HDL64E:
            return MODELS[named], "strongest"
        types = {p[1204] for p in packets}
        variant = "S3" if ord("W") in types else "S2" if types & set(HDL64E_STATUS_TYPES) else "S1"
        return MODELS[f"HDL-64E {variant}"], "strongest"
    mode = RETURN_MODE_BYTES.get(mode_byte, "strongest")
    if product in AMBIGUOUS:
        names = AMBIGUOUS[product]
        return MODELS[named if named in names else names[0]], mode
    for m in MODELS.values():
        if m.factory_id == product:
            return m, mode
    known = FACTORY_NAMES.get(product, "an unknown product")
    raise SensorError(f"unknown lidar model: packets carry product id 0x{product:02x} ({known}); "
                      f"gapperc's sensor table has {', '.join(MODELS)}")


def detect_from_packet(packet: bytes) -> tuple[LidarModel, str]:
    """:func:`detect_from_packets` of one packet."""
    return detect_from_packets([packet])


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
