"""Where an environment's grids come from: ``gt`` (the paper's training map), ``lidar`` (the full
simulated VLP-16 and perception stack), ``gt+noise`` (ground truth corrupted the way lidar grids are
wrong) or ``gt+view`` (a 2-D raycast on ground truth, :mod:`gapperc.sim.view_source`). All follow
one protocol, so an environment takes any of them."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from gapperc.errors import ConfigError
from gapperc.grid import CELL_X, CELL_Y, FREE, OCCUPIED, UNKNOWN
from gapperc.perception.ground_truth import ground_truth_grids, ground_truth_grids_many, world_raster
from gapperc.sim.noise_model import NoiseModel, default_noise_model, draw_many, load_noise_model, shadowed
from gapperc.sim.physics import CONTROL_DT, RobotSim
from gapperc.sim.view_source import ViewConfig, ViewMap
from gapperc.world.doorway import swing_leaves
from gapperc.world.world import World

if TYPE_CHECKING:  # the sensors stage is imported when a lidar source is made
    from gapperc.sensors import NoiseConfig, OdometryNoise, Scan, SensorConfig, Trajectory

@dataclass(frozen=True)
class LidarProfile:
    """How much of the lidar a lidar grid source simulates. ``full`` is the sensor as modelled, the
    reference of every evaluation; a training profile casts fewer rays where the grid does not show
    it (``tools/bench_lidar_profile.py`` measures its speed and its disagreement with ``full``)."""

    subrays: int | None = None
    """Sub-rays per axis of the divergence footprint (None: the noise preset's; 1: the central ray)."""
    angular_jitter: bool = True
    """Keep the preset's angular jitter of each beam (False: exact beam directions)."""
    firing_stride: int = 1
    """Every k-th firing cycle simulated (:attr:`SensorConfig.firing_stride`)."""

    def apply(self, noise: NoiseConfig, sensor: SensorConfig) -> tuple[NoiseConfig, SensorConfig]:
        from dataclasses import replace

        if self.subrays is not None:
            noise = replace(noise, subrays=self.subrays)
        if not self.angular_jitter:
            noise = replace(noise, angle_sigma=0.0)
        return noise, replace(sensor, firing_stride=self.firing_stride)


LIDAR_PROFILES = {"full": LidarProfile(), "train": LidarProfile(subrays=1, angular_jitter=False, firing_stride=4)}
"""The named lidar profiles (``OnlineConfig.lidar_profile``). ``train`` keeps the range noise, the
per-laser bias, the dropout, the odometry error and the body's blind zone, and casts a quarter of
the central rays: 1.0 % of the grid's cells differ from the full lidar's on the same poses, at
2.6-3.0 times its vector env's steps per second with 4 members and 3.0-4.1 with 16 (three runs;
docs/experiments.md, tools/bench_lidar_profile.py)."""

LEAF_RESYNC_RAD = np.deg2rad(2.0)
"""A leaf that swung further than this is moved in the lidar's and ground truth's world too."""


class GridSource(Protocol):
    def reset(self, world: World, sim: RobotSim, rng: np.random.Generator) -> None: ...

    def observe(self, sim: RobotSim) -> np.ndarray:
        """(80, 80) uint8 grid at the robot's current pose, after a step (or the reset)."""
        ...

    def states(self) -> np.ndarray:
        """(80, 80) uint8 FREE / OCCUPIED / UNKNOWN of the last observation (what a behaviour stack
        plans on: its binary grid is ``states != FREE``)."""
        ...


class _LeafTracking:
    """Keeps a copy of the world whose leaves follow the physics."""

    def track(self, world: World, sim: RobotSim) -> None:
        """Start an episode in ``world`` with its leaves where it has them."""
        self._base_world = self.world = world
        self._angles = np.zeros(len(sim.leaf_joints))

    def sync(self, sim: RobotSim) -> bool:
        """Move the leaves of this source's ``world`` to where the physics has them (when one swung
        further than LEAF_RESYNC_RAD); whether the world changed."""
        if not sim.leaf_joints:
            return False
        angles = sim.leaf_angles()
        if np.max(np.abs(angles - self._angles)) < LEAF_RESYNC_RAD:
            return False
        self._angles = angles
        self.world = swing_leaves(self._base_world, angles)
        return True


class GroundTruthSource(_LeafTracking):
    """The paper's training map: every cell known, free (0) or occupied (1), so its three states
    are the grid itself."""

    def reset(self, world, sim, rng):
        self.track(world, sim)

    def observe(self, sim):
        self.sync(sim)
        self._states = ground_truth_grids(self.world, sim.pose2d()[None])[0]
        return self._states

    def states(self):
        return self._states

    @staticmethod
    def observe_many(sources: list[GroundTruthSource], sims: list[RobotSim]) -> list[np.ndarray]:
        """:meth:`observe` of many (source, sim) pairs, one vectorised crop whatever their worlds:
        the same grids, for a vector env's ground-truth members at once."""
        for src, sim in zip(sources, sims):
            src.sync(sim)
        out = list(ground_truth_grids_many([s.world for s in sources], np.stack([m.pose2d() for m in sims])))
        for src, g in zip(sources, out):
            src._states = g
        return out


@dataclass(frozen=True, eq=False)
class Revolution:
    """One revolution a :class:`LidarGridSource` simulated and fused: the ``scan``, the ``true`` and
    ``believed`` trajectories over it and ``states``, the three-state grid (80, 80)
    at the believed pose of the scan's end, after fusing it."""

    scan: Scan
    true: Trajectory
    believed: Trajectory
    states: np.ndarray


class LidarGridSource(_LeafTracking):
    """Simulates the revolution of the last control step and fuses it (0.1 s = one revolution at
    600 RPM); ``warmup`` revolutions at the start pose before the first observation.
    ``on_revolution`` (optional) gets every :class:`Revolution`, warm-up ones included: what a
    recorder writes."""

    def __init__(self, noise: str | NoiseConfig = "default", odometry: str | OdometryNoise = "none", warmup: int = 5,
                 seed: int = 0, on_revolution: Callable[[Revolution], None] | None = None,
                 sensor: SensorConfig | None = None, self_occlusion: bool = True,
                 profile: str | LidarProfile = "full"):
        """``noise`` and ``odometry``: a preset's name or the config itself; ``sensor`` (default
        :class:`SensorConfig`) and ``self_occlusion`` (the robot's body blocks beams) as in
        :class:`LidarSimulator`: what ``noise-report``'s ablation varies. ``profile``: a
        :data:`LIDAR_PROFILES` name or a profile, applied to whatever noise an episode draws."""
        from gapperc.sensors import SensorConfig, odometry_preset, preset

        self.sensor = sensor or SensorConfig()
        self.noise = preset(noise) if isinstance(noise, str) else noise
        self.odometry = odometry_preset(odometry) if isinstance(odometry, str) else odometry
        self.self_occlusion = self_occlusion
        self.warmup, self.seed = warmup, seed
        self.on_revolution = on_revolution
        if isinstance(profile, str) and profile not in LIDAR_PROFILES:
            raise ConfigError(f"unknown lidar profile {profile!r}; known: {', '.join(LIDAR_PROFILES)}")
        self.profile = LIDAR_PROFILES[profile] if isinstance(profile, str) else profile

    def _simulator(self):
        from gapperc.sensors import LidarSimulator

        noise, sensor = self.profile.apply(self.noise, self.sensor)
        return LidarSimulator(self.world, sensor, noise, seed=self._seed, self_occlusion=self.self_occlusion,
                              threads=1)

    def reset(self, world, sim, rng):
        from gapperc.perception import PerceptionStack
        from gapperc.sensors import Trajectory

        self.track(world, sim)
        self._seed = int(rng.integers(2**31))
        self.lidar = self._simulator()
        self.stack = PerceptionStack(sensor=self.sensor)
        from gapperc.sensors.noise import OdometryRun

        # the drift's direction from the episode's stream as before; its heading sign and the jitter
        # from a stream of their own, so that exact odometry leaves every other draw as it was
        self._odometry = OdometryRun(self.odometry, np.random.default_rng([self._seed, 2]),
                                     direction=rng.uniform(-np.pi, np.pi))
        self._last = sim.pose6()
        self._last_believed = self._last.copy()
        self._odometry.begin(self._last)
        self._t0 = self.warmup * CONTROL_DT  # lidar time = simulation time + warm-up
        still = Trajectory.static(sim.pose2d())
        for k in range(self.warmup):
            self._fuse(self.lidar.scan(still, k * CONTROL_DT, (k + 1) * CONTROL_DT), still, still)
        self._states = self.states_at(self._last_believed[[0, 1, 5]])

    def _fuse(self, scan, true, believed) -> None:
        self.stack.update(scan, believed)
        if self.on_revolution is not None:
            end = believed.pose2d(np.array([scan.end]))[0]
            self.on_revolution(Revolution(scan, true, believed, self.states_at(end)))

    def observe(self, sim):
        from gapperc.sensors import Trajectory

        if sim.time <= 0.0:  # the reset's observation: the warm-up has fused up to now
            return (self._states != FREE).astype(np.uint8)
        if self.sync(sim):
            self.lidar = self._simulator()
        now = sim.pose6()
        t0, t1 = self._t0 + sim.time - CONTROL_DT, self._t0 + sim.time
        true = Trajectory(np.array([t0, t1]), np.stack([self._last, now]))
        now_believed = self._odometry.travel(now)
        believed = Trajectory(np.array([t0, t1]), np.stack([self._last_believed, now_believed]))
        self._fuse(self.lidar.scan(true, t0, t1), true, believed)
        self._last, self._last_believed = now, now_believed
        self._states = self.states_at(now_believed[[0, 1, 5]])
        return (self._states != FREE).astype(np.uint8)

    def states(self):
        return self._states

    def states_at(self, pose: np.ndarray) -> np.ndarray:
        """The perception stack's three-state grid (80, 80) at ``pose`` (3,) (FREE / OCCUPIED /
        UNKNOWN), from everything fused so far."""
        return self.stack.states(np.asarray(pose, float)[None])[0]


class HandSetCorruption:
    """The first, hand-set ``gt+noise`` (kept for comparison: ``noise_model="handset"``): cells the
    sensor cannot see from the robot are unknown (shadows behind obstacles, beyond ``view_m``);
    mixed pixels grow obstacle edges into free space (``p_dilate`` per free neighbour of an
    obstacle cell); scattered false obstacles (``p_speckle``) and holes in thin obstacles
    (``p_hole``); the whole crop shifted by up to ``shift_cells`` (pose error). Stateless."""

    def __init__(self, p_dilate=0.3, p_speckle=0.002, p_hole=0.03, shift_cells=1, view_m=5.5):
        self.p_dilate, self.p_speckle, self.p_hole = p_dilate, p_speckle, p_hole
        self.shift_cells, self.view_m = shift_cells, view_m
        self._dist = np.hypot(CELL_X[:, None], CELL_Y[None, :])

    def episode(self, pose: np.ndarray) -> "HandSetCorruption":
        return self

    def draw(self, g: np.ndarray, pose: np.ndarray, step: int, rng: np.random.Generator) -> np.ndarray:
        """Three-state grid (80, 80) of ground truth ``g`` with this source's errors."""
        occ = g.astype(bool)
        k = int(rng.integers(-self.shift_cells, self.shift_cells + 1)) if self.shift_cells else 0
        j = int(rng.integers(-self.shift_cells, self.shift_cells + 1)) if self.shift_cells else 0
        occ = np.roll(occ, (k, j), axis=(0, 1))
        edge = np.zeros_like(occ)
        edge[1:] |= occ[:-1]
        edge[:-1] |= occ[1:]
        edge[:, 1:] |= occ[:, :-1]
        edge[:, :-1] |= occ[:, 1:]
        grow = edge & ~occ & (rng.random(occ.shape) < self.p_dilate)
        holes = occ & (rng.random(occ.shape) < self.p_hole)
        out = (occ | grow | (rng.random(occ.shape) < self.p_speckle)) & ~holes
        hidden = (shadowed(occ) | (self._dist > self.view_m)) & ~out
        return np.where(out, OCCUPIED, np.where(hidden, UNKNOWN, FREE)).astype(np.uint8)


def make_noise_model(name: str | os.PathLike | NoiseModel = "default"):
    """A ``gt+noise`` corruption: ``default`` (the fitted model shipped with gapperc), ``handset``
    (:class:`HandSetCorruption`), the path of a ``gapperc fit-noise`` model, or a model itself."""
    if isinstance(name, (NoiseModel, HandSetCorruption)):
        return name
    if str(name) == "default":
        return default_noise_model()
    if str(name) == "handset":
        return HandSetCorruption()
    from gapperc.files import note_input

    note_input(name)
    return load_noise_model(name)


class NoisyGroundTruthSource(GroundTruthSource):
    """Ground truth corrupted the way lidar grids are wrong: by default the fitted
    :class:`~gapperc.sim.noise_model.NoiseModel` (``gapperc fit-noise``), drawn per cell from what
    ground truth shows around it, the episode's step and what the lidar has had in view so far."""

    def __init__(self, noise_model: str | os.PathLike | NoiseModel = "default", coherence_m: float = 0.0):
        """``coherence_m`` > 0 (a fitted model only): each episode draws from one world-fixed field
        of uniforms correlated over that length, so errors lie along walls and stay put from step
        to step as the lidar's do (:func:`~gapperc.sim.noise_model.coherent_uniforms`)."""
        self.model = make_noise_model(noise_model)
        if coherence_m < 0 or (coherence_m > 0 and not isinstance(self.model, NoiseModel)):
            raise ConfigError(f"coherence_m must be >= 0, and needs a fitted noise model; got {coherence_m}")
        self.coherence_m = coherence_m

    def reset(self, world, sim, rng):
        super().reset(world, sim, rng)
        self.rng = rng
        self.episode = (self.model.episode(sim.pose2d(), self.coherence_m, rng) if self.coherence_m > 0
                        else self.model.episode(sim.pose2d()))  # the hand-set corruption takes the pose alone
        self.step = 0

    def observe(self, sim):
        pose = sim.pose2d()
        self._states = self.episode.draw(super().observe(sim), pose, self.step, self.rng)
        self.step += 1
        return (self._states != FREE).astype(np.uint8)

    @staticmethod
    def observe_many(sources: list[NoisyGroundTruthSource], sims: list[RobotSim]) -> list[np.ndarray]:
        """:meth:`observe` of many (source, sim) pairs: one crop per world, one batch of draws
        (members of one fitted model; others draw each in turn)."""
        truth = GroundTruthSource.observe_many(sources, sims)
        if not all(s.model is sources[0].model and isinstance(s.model, NoiseModel) for s in sources):
            states = [s.episode.draw(g, m.pose2d(), s.step, s.rng) for s, g, m in zip(sources, truth, sims)]
        else:
            states = draw_many([s.episode for s in sources], np.stack(truth), np.stack([m.pose2d() for m in sims]),
                               [s.step for s in sources], [s.rng for s in sources])
        out = []
        for s, st in zip(sources, states):
            s._states, s.step = st, s.step + 1
            out.append((st != FREE).astype(np.uint8))
        return out


class ViewedGroundTruthSource(_LeafTracking):
    """``gt+view``: ground truth as a lidar would have it in view (:mod:`gapperc.sim.view_source`),
    each scan fused at the pose ``odometry`` (a preset's name or config) reports, as the lidar
    source does. Each member fuses and reads its own map in a few hundred microseconds, so a vector
    env does not batch it."""

    def __init__(self, view: ViewConfig | None = None, odometry: str | OdometryNoise = "none"):
        from gapperc.sensors import odometry_preset

        self.view = view or ViewConfig()
        self.odometry = odometry_preset(odometry) if isinstance(odometry, str) else odometry

    def reset(self, world, sim, rng):
        from gapperc.sensors.noise import OdometryRun

        self.track(world, sim)
        self.rng = np.random.default_rng(int(rng.integers(2**63)))
        self._odometry = OdometryRun(self.odometry, np.random.default_rng([int(rng.integers(2**31)), 2]),
                                     direction=rng.uniform(-np.pi, np.pi))
        self._odometry.begin(sim.pose6())
        self.believed = sim.pose2d()
        self.map = ViewMap(world_raster(world), self.view)
        for _ in range(self.view.warmup):
            self.map.scan(self.world, self.believed, self.rng)
        self._states = self.map.grid(self.believed)

    def observe(self, sim):
        if sim.time > 0.0:  # the reset's observation is the warm-up's: fuse the scan of the step just taken
            self.sync(sim)
            now = sim.pose6()
            self.believed = self._odometry.travel(now)[[0, 1, 5]]
            self.map.scan(self.world, now[[0, 1, 5]], self.rng, self.believed)
            self._states = self.map.grid(self.believed)
        return (self._states != FREE).astype(np.uint8)

    def states(self):
        return self._states


def make_grid_source(name: str, **kw) -> GridSource:
    sources = {"gt": GroundTruthSource, "lidar": LidarGridSource, "gt+noise": NoisyGroundTruthSource,
               "gt+view": ViewedGroundTruthSource}
    if name not in sources:
        raise ConfigError(f"unknown grid source {name!r}; known: {', '.join(sources)}")
    return sources[name](**kw)
