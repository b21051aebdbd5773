"""Where bag-to-grid gets scans and poses from: one small class per source kind, one contract.

A lidar source turns one message into a :class:`Scan` (points in the sensor frame, absolute stamp).
Registered: ``sensor_msgs/msg/PointCloud2`` (fields read by name and offset) and
``velodyne_msgs/msg/VelodyneScan`` (raw packets, decoded with velodyne-decoder).
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from gapperc.bags.convert import cloud_points, header_s
from gapperc.bags.types import BagError, LidarModelError
from gapperc.errors import SensorError
from gapperc.sensors.models import LidarModel, detect_from_cloud, detect_from_packets
from gapperc.sensors.scan import POINT_DTYPE, Scan


class LidarMessageSource(Protocol):
    """Turns one lidar message of type ``msgtype`` into a Scan; built with the model the user named
    (None: detect it)."""

    msgtype: str

    def __init__(self, named: str | None = None): ...

    def scan(self, msg, t_ns: int) -> Scan: ...


def cloud_model(scans: list[Scan]) -> LidarModel | None:
    """The model a recording of clouds came from, by rings and elevations; ``None`` where the clouds
    carry no rings that a model in the table explains."""
    xyz = np.concatenate([s.xyz for s in scans[:5]]).astype(np.float64)
    ring = np.concatenate([s.points["ring"] for s in scans[:5]])
    try:
        return detect_from_cloud(xyz, ring)
    except SensorError:
        return None


class PointCloud2Source:
    """Clouds of any driver (see :func:`gapperc.bags.convert.cloud_points`). ``untimed`` counts the
    clouds without per-point time: those are fused without de-skew."""

    msgtype = "sensor_msgs/msg/PointCloud2"

    def __init__(self, named: str | None = None):
        self.untimed = 0

    def scan(self, msg, t_ns: int) -> Scan:
        pts, timed = cloud_points(msg)
        self.untimed += not timed
        return Scan(header_s(msg.header), pts, np.zeros(0, POINT_DTYPE), np.zeros((0, 3), np.float32))


class VelodyneScanSource:
    """Raw Velodyne packets, of the model their factory bytes name (a model outside
    :data:`gapperc.sensors.models.MODELS` is refused). ``time`` of each point is made relative to
    the scan's first firing."""

    msgtype = "velodyne_msgs/msg/VelodyneScan"

    def __init__(self, named: str | None = None):
        import velodyne_decoder as vd

        self.vd = vd
        self.named = named
        self.model: LidarModel | None = None
        self.return_mode: str | None = None
        self.decoder = None

    def _detect(self, packets: list[bytes]) -> None:
        try:
            model, mode = detect_from_packets(packets, self.named)
        except SensorError as err:
            raise LidarModelError(str(err)) from err
        if self.model is None:
            self.model, self.return_mode = model, mode
            config = self.vd.Config(model=getattr(self.vd.Model, model.decoder_model))
            if model.factory_id is None:  # the HDL-64E's bundled calibrations are per unit: decode with the table
                config.calibration = self.vd.Calibration.from_string(model.decoder_calibration())
            self.decoder = self.vd.ScanDecoder(config)
        elif model is not self.model and not (model.factory_id is None and self.model.factory_id is None):
            raise BagError(f"packets of a {model.name} among those of a {self.model.name}")

    def scan(self, msg, t_ns: int) -> Scan:
        """The scan of one VelodyneScan message. Refused (BagError, the message skipped): a packet of
        the wrong size or of another model, or packet stamps that are zero, negative or do not
        increase (the decoder times every point from them)."""
        vd = self.vd
        if not len(msg.packets):
            raise BagError("VelodyneScan without packets")
        stamps = np.array([p.stamp.sec * 1_000_000_000 + p.stamp.nanosec for p in msg.packets], np.int64)
        bad = (stamps <= 0) | np.concatenate([[False], np.diff(stamps) <= 0])
        if bad.any():
            raise BagError(f"packet stamps zero, negative or not increasing ({int(bad.sum())} of {len(stamps)} "
                           "packets)")
        pv, raws = vd.PacketVector(), []
        for p in msg.packets:
            data = np.asarray(p.data, np.uint8)
            if data.size != vd.PACKET_SIZE:
                raise BagError(f"Velodyne packet of {data.size} bytes, expected {vd.PACKET_SIZE}")
            raws.append(data.tobytes())
            pv.append(vd.VelodynePacket(p.stamp.sec + p.stamp.nanosec * 1e-9, raws[-1]))
        self._detect(raws)
        try:
            stamp, raw = self.decoder.decode(pv, as_pcl_structs=True)
        except (RuntimeError, ValueError) as err:
            raise BagError(f"velodyne-decoder could not decode the packets ({err})") from err
        pts = np.zeros(len(raw), POINT_DTYPE)
        for f in ("x", "y", "z", "intensity", "ring"):
            pts[f] = raw[f]
        t = raw["time"].astype(np.float64)
        t0 = float(t.min()) if len(t) else 0.0
        pts["time"] = t - t0
        return Scan(float(stamp.host) + t0, pts, np.zeros(0, POINT_DTYPE), np.zeros((0, 3), np.float32))


LIDAR_SOURCES: dict[str, type[LidarMessageSource]] = {PointCloud2Source.msgtype: PointCloud2Source,
                                  VelodyneScanSource.msgtype: VelodyneScanSource}
"""The explicit registry of lidar message types bag-to-grid reads."""
