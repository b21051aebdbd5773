"""The ``gapperc`` command: argument parsing only; each subcommand is one call into a stage."""
from __future__ import annotations

import functools
import math
import sys
from pathlib import Path
from typing import Optional

import typer

from gapperc.choices import (BackendKind, CloudFormat, CloudFrame, Distro, Drive, GridSource, LidarPreset, Physics,
                             PoseSource, Preset, ReturnMode, Start, Storage, Suite)

app = typer.Typer(help="gapperc: occupancy-map perception and datasets for robots that pass narrow gaps.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False, rich_markup_mode=None)


def _is_output(name: str) -> bool:
    return name == "out" or name.endswith("_out")


def guarded(fn):
    """Run a command in its own :func:`~gapperc.files.input_scope`, with every path argument that is
    not an output (``--out``, ``--*-out``) noted as an input that nothing may overwrite; turn a
    user-caused :class:`GapperError`, or a file system's refusal (read-only, full, a file where a
    folder is expected), into one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from gapperc.errors import GapperError
        from gapperc.files import input_scope, note_input

        try:
            with input_scope():
                for name, value in kwargs.items():
                    if _is_output(name):
                        continue
                    for v in value if isinstance(value, (list, tuple)) else [value]:
                        note_input(*(v.split(",") if isinstance(v, str) else [v]))
                return fn(*args, **kwargs)
        except GapperError as err:
            typer.echo(f"gapperc: error: {err}", err=True)
            raise typer.Exit(2) from None
        except OSError as err:
            where = f"{err.filename}: " if err.filename else ""
            typer.echo(f"gapperc: error: {where}{err.strerror or err}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def finite(value: Optional[float]) -> Optional[float]:
    """Option callback: NaN and infinities are refused where they enter."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


def positive(value: Optional[float]) -> Optional[float]:
    if finite(value) is not None and value <= 0:
        raise typer.BadParameter(f"must be > 0, got {value}")
    return value


SEED = dict(min=0, help="Seed of every random draw (>= 0).")
CONFIG_SEED = dict(min=0, help="Seed of every random draw (>= 0) [default: --config's seed, else 0].")
BACKEND = dict(help="Where the tasks run: local processes, or Ray tasks (pip install 'gapperc[ray]'); the same "
                    "bytes either way.")
ADDRESS = dict(help="--backend ray: the cluster's address (host:port of `ray start --head`, or 'auto') [default: "
                    "a local Ray cluster for this run].")
PHYSICS = dict(help="Robot physics: as modelled (traction from the contact), worn tracks, a slippery floor, a "
                    "heavy high payload, or legacy (the fixed-traction model of every figure before 2026-12-20).")
DRIVE = dict(help="Command path: as modelled, 0.5 s lag and half the acceleration, 10 % noise.")
NOISE = dict(help="Lidar noise preset of the lidar grids.")
ODOMETRY = dict(help="Odometry error preset of the lidar grids.")
START = dict(help="Start distribution: the environment's, 0.5 m closer in a smaller disc, headings 0.5 rad wider, "
                  "both.")


def _condition(physics, drive, noise, odometry, start):
    from gapperc.sim.conditions import Condition

    return Condition(physics=physics.value, drive=drive.value, noise=noise.value, odometry=odometry.value,
                     start=start.value)


def _workers(what: str):
    """The ``--workers`` option of a command that takes ``--backend``."""
    return typer.Option(1, min=1, help=f"{what} (with --backend ray and no --address: the local Ray cluster's CPUs).")


def _backend(kind: BackendKind, workers: int, address: Optional[str]):
    from gapperc.parallel import Backend

    return Backend(kind.value, workers, address)


@app.command("make-world")
@guarded
def make_world(
    out: Path = typer.Option(..., "--out", help="Output folder of the world set (written atomically)."),
    set_name: Optional[str] = typer.Option(None, "--set", help="Named world set: train (98), val (30), test (30), "
                                           "benchmark (100), building (100), smoke (3), narrow (20 impassable), "
                                           "sweep (18, 0.78-0.95 m)."),
    seed: int = typer.Option(0, min=0, help="Seed of a custom world (or of the first of --count custom worlds)."),
    count: int = typer.Option(1, min=1, help="Number of custom worlds, seeds seed..seed+count-1."),
    door_type: Optional[str] = typer.Option(None, help="Force a door type: plain, single, double, frame, threshold."),
    width_min: Optional[float] = typer.Option(None, callback=positive, help="Minimum gap width, m (default 0.80)."),
    width_max: Optional[float] = typer.Option(None, callback=positive, help="Maximum gap width, m (default 0.85)."),
    clutter_max: Optional[int] = typer.Option(None, min=0, help="Maximum number of clutter boxes (default 3)."),
    config: Optional[Path] = typer.Option(None, help="TOML file of DoorwayConfig keys (gapperc/world/doorway.py)."),
    overwrite: bool = typer.Option(False, help="Replace an existing non-empty output folder."),
) -> None:
    """Generate doorway worlds: one PLY mesh and one JSON sidecar each, plus set.json."""
    from gapperc.config import build_config
    from gapperc.world import DoorwayConfig, make_doorway, make_world_set, save_world_set

    base = build_config(DoorwayConfig, config)
    over = {}
    if width_min is not None or width_max is not None:
        over["width"] = (width_min if width_min is not None else base.width[0],
                         width_max if width_max is not None else base.width[1])
    if clutter_max is not None:
        over["clutter"] = (min(base.clutter[0], clutter_max), clutter_max)
    cfg = build_config(DoorwayConfig, config, **over)
    if set_name is not None:
        worlds = make_world_set(set_name, cfg)
        info = {"set": set_name}
    else:
        worlds = [make_doorway(cfg, seed=seed + i, door_type=door_type) for i in range(count)]
        info = {"set": "custom", "seed": seed}
    save_world_set(worlds, out, info=info, overwrite=overwrite)
    n_imp = sum(not w.meta.passable for w in worlds)
    widths = [w.meta.width for w in worlds]
    typer.echo(f"wrote {len(worlds)} worlds to {out} (widths {min(widths):.3f}-{max(widths):.3f} m, "
               f"{n_imp} impassable)")


@app.command("render-grid")
@guarded
def render_grid(
    world: Path = typer.Argument(..., help="World sidecar, mesh or world-set folder."),
    out: Path = typer.Option(..., "--out", help="Output PNG (one world) or folder (several)."),
    x: Optional[float] = typer.Option(None, callback=finite,
                                      help="Pose x, m (default the gap behaviour's start pose)."),
    y: Optional[float] = typer.Option(None, callback=finite, help="Pose y, m (default the start pose)."),
    yaw: Optional[float] = typer.Option(None, callback=finite, help="Pose yaw, rad (default facing the gap)."),
    overwrite: bool = typer.Option(False, help="Replace an existing PNG, or a folder gapperc wrote."),
) -> None:
    """Render the ground-truth 80x80 grid of a world at a pose as a PNG."""
    from gapperc.perception.render_world import render_world_grids

    for name, pose, path in render_world_grids(world, out, x=x, y=y, yaw=yaw, overwrite=overwrite):
        typer.echo(f"{name}: pose ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.2f}) -> {path}")


@app.command("raycast-world")
@guarded
def raycast_world(
    world: Path = typer.Argument(..., help="World sidecar or mesh (with its sidecar beside it)."),
    out: Path = typer.Option(..., "--out", help="Output .npz file (--format npz) or folder (other formats)."),
    trajectory: Optional[Path] = typer.Option(None,
                                              help="Timed poses: CSV t,x,y,yaw (or t,x,y,z,roll,pitch,yaw) or .npz "
                                                         "(default: straight through the gap at 0.5 m/s)."),
    duration: Optional[float] = typer.Option(None, callback=positive,
                                             help="Seconds to simulate (default: the whole trajectory)."),
    noise: LidarPreset = typer.Option(LidarPreset.default, help="Lidar noise preset."),
    odometry: Preset = typer.Option(Preset.none, help="Odometry error preset of the believed poses."),
    sensor_model: str = typer.Option("VLP-16", help="The Velodyne simulated, its laser table and firing timing: "
                                     "VLP-16, Puck Hi-Res, VLP-32A, VLP-32B, VLP-32C, HDL-32E, HDL-64E S1/S2/S3, "
                                     "VLS-128."),
    rpm: float = typer.Option(600.0, callback=finite, help="Puck spin, 300-1200 RPM."),
    return_mode: ReturnMode = typer.Option(ReturnMode.strongest, help="Returns per beam (single = strongest)."),
    tilt_deg: float = typer.Option(45.0, callback=finite, help="Puck tilt from vertical, degrees."),
    gimbal_rev_s: float = typer.Option(0.5, callback=finite, help="Gimbal spin, rev/s (0: fixed puck)."),
    mount_height: float = typer.Option(0.85, callback=finite, help="Gimbal height above base_link, m."),
    range_max: float = typer.Option(100.0, callback=positive, help="Maximum range, m."),
    fmt: CloudFormat = typer.Option(CloudFormat.npz, "--format",
                            help="npz (one file), npz-per-rev, pcd or ply (one file per revolution), "
                                                    "or bag (PointCloud2 and poses; see --storage)."),
    storage: Storage = typer.Option(Storage.mcap, help="Bag storage for --format bag."),
    packets: bool = typer.Option(False, help="With --format bag: the sensor's raw data packets (VelodyneScan on "
                                 "/velodyne_packets) instead of PointCloud2."),
    frame: CloudFrame = typer.Option(CloudFrame.map, help="Frame of PCD/PLY clouds: map (undistorted) or sensor."),
    seed: int = typer.Option(0, **SEED),
    overwrite: bool = typer.Option(False,
                                   help="Replace an existing output file, or a folder gapperc wrote (never a bag)."),
) -> None:
    """Simulate the tilted spinning Velodyne (VLP-16 unless --sensor-model) driving through a world; write its
    clouds."""
    from tqdm import tqdm

    from gapperc.files import claim_output
    from gapperc.sensors import SensorConfig, Trajectory, odometry_preset, preset
    from gapperc.sensors.run import write_raycast
    from gapperc.sensors.run import raycast_world as run
    from gapperc.world import load_world, world_files

    from gapperc.errors import ConfigError

    if packets and fmt != CloudFormat.bag:
        raise ConfigError("--packets writes a bag: give --format bag")
    inputs = world_files(world) + ([trajectory] if trajectory else [])
    if fmt != CloudFormat.bag:
        claim_output(out, inputs=inputs, overwrite=overwrite, folder=fmt != CloudFormat.npz)
    odo, noise_cfg = odometry_preset(odometry.value), preset(noise.value)
    w = load_world(world)
    sensor = SensorConfig(model=sensor_model, rpm=rpm, return_mode=return_mode.value, tilt_deg=tilt_deg,
                          gimbal_rev_s=gimbal_rev_s, mount_xyz=(0.0, 0.0, mount_height), range_max=range_max)
    traj = Trajectory.load(trajectory) if trajectory else None
    with tqdm(desc="revolutions", unit="rev", disable=None) as bar:
        res = run(w, traj, duration=duration, sensor=sensor, noise=noise_cfg, odometry=odo,
                  seed=seed, progress=bar.update)
    if fmt == CloudFormat.bag:
        from gapperc.bags.episode_io import write_raycast_bag

        path = write_raycast_bag(res, out, storage=storage.value, packets=packets)
    else:
        path = write_raycast(res, out, fmt.value, frame=frame.value, overwrite=overwrite)
    s = res.summary()
    typer.echo(f"{s['revolutions']} revolutions, {s['points']:,} points, no-return rate {s['no_return_rate']:.1%}, "
               f"{s['wall_s']:.2f} s ({s['beams_per_s'] / 1e6:.2f} M beams/s) -> {path}")


@app.command()
@guarded
def fuse(
    clouds: Path = typer.Argument(..., help="Clouds .npz written by raycast-world (with its poses)."),
    out: Path = typer.Option(..., "--out", help="Output grids .npz; STEM.png / STEM.mp4 previews and "
                                                "STEM.metrics.json (with --world) beside it."),
    world: Optional[Path] = typer.Option(None, help="The world the clouds came from: adds ground truth and metrics."),
    use_true_poses: bool = typer.Option(False, help="Fuse with the true poses instead of the believed ones."),
    preview: bool = typer.Option(True, help="Write the PNG strip and MP4 preview."),
    overwrite: bool = typer.Option(False, help="Replace existing grids, previews and metrics."),
) -> None:
    """Fuse lidar clouds into robot-centric 80x80 grids (perception stack)."""
    from tqdm import tqdm

    from gapperc.evaluate.preview import preview_paths
    from gapperc.files import claim_outputs
    from gapperc.perception.run import fuse_scans, load_clouds, metrics_path, save_fused
    from gapperc.world import load_world, world_files

    scans, believed, true, sensor = load_clouds(clouds)  # a missing or foreign input is named first
    w = load_world(world) if world else None
    claim_outputs([out, *(preview_paths(out.with_suffix("")) if preview else ()),
                   *([metrics_path(out)] if world else ())],
                  inputs=[clouds] + (world_files(world) if world else []), overwrite=overwrite)
    with tqdm(total=len(scans), desc="scans", unit="scan", disable=None) as bar:
        res = fuse_scans(scans, true if use_true_poses else believed, true=true, sensor=sensor, world=w,
                         progress=bar.update)
    path = save_fused(res, out)
    written = [path]
    if preview:
        from gapperc.evaluate.preview import write_preview

        written += write_preview(res, out.with_suffix(""))
    st = res.stats
    line = (f"{len(scans)} scans fused, {st['points']:,} points, {st['rejected_non_finite']} non-finite and "
            f"{st['rejected_out_of_range']} out-of-range rejected")
    if res.metrics:
        m = res.metrics[-1]
        line += (f"; last grid: occupied IoU {m['occupied']['iou']:.3f}, unknown {m['unknown_fraction']:.1%}, "
                 f"gap {m['gap']['width_m']:.2f} m ({'open' if m['gap']['open'] else 'closed'})")
    typer.echo(line)
    for p in written:
        typer.echo(f"wrote {p}")


@app.command()
@guarded
def record(
    world: Path = typer.Argument(..., help="World sidecar or mesh."),
    out: Path = typer.Option(..., "--out",
                             help="Output bag (a folder for ROS 2, a .bag file for ROS 1); never overwritten."),
    storage: Storage = typer.Option(Storage.mcap, help="Bag storage: mcap or sqlite3 (ROS 2), or ros1."),
    distro: Distro = typer.Option(Distro.humble, help="ROS 2 distribution of the type store."),
    seconds: float = typer.Option(15.0, callback=positive, help="Episode length after 0.5 s of standing still, s."),
    noise: LidarPreset = typer.Option(LidarPreset.default, help="Lidar noise preset."),
    odometry: Preset = typer.Option(Preset.none, help="Odometry error preset of /odom."),
    seed: int = typer.Option(0, **SEED),
) -> None:
    """Roll out one episode of the selection env with τ = its label (the scripted gap behaviour at the gap,
    go-to-goal elsewhere), lidar and perception; write it as a bag."""
    from tqdm import tqdm

    from gapperc.bags.record import record_episode
    from gapperc.world import load_world

    w = load_world(world)
    with tqdm(total=int(round(seconds / 0.1)) + 5, desc="steps", unit="step", disable=None) as bar:
        r = record_episode(w, out, storage=storage.value, distro=distro.value, seconds=seconds, noise=noise.value,
                           odometry=odometry.value,
                           seed=seed, progress=bar.update)
    typer.echo(f"{r.steps} steps, reached {r.reached} -> {r.path}")


LIDAR_MODEL_HELP = ("The lidar model where the recording cannot tell it: VLP-32A or VLP-32B (one product id), an "
                    "HDL-64E's variant, a cloud's model [default: from the packets, or the clouds' rings].")


@app.command("bag-to-grid")
@guarded
def bag_to_grid(
    bags: list[Path] = typer.Argument(...,
                                      help="Bags: ROS 2 folders (sqlite3 or mcap), bare .mcap files or ROS 1 .bag."),
    out: Path = typer.Option(..., "--out", help="Output grid shard (.npz); a preview STEM.png beside it."),
    lidar_topic: Optional[str] = typer.Option(None,
                                              help="Lidar topic (default: the first PointCloud2 or VelodyneScan)."),
    pose_topic: Optional[str] = typer.Option(None, help="Odometry (or /tf) topic of the poses (default: auto)."),
    pose_source: PoseSource = typer.Option(PoseSource.auto, help="Where the poses come from (none: a static sensor)."),
    sensor_height: Optional[float] = typer.Option(None, callback=finite, help="Height above the ground of a static "
                                                  "sensor (default: fitted to the ground plane) or of the gimbal "
                                                  "(default 0.85), m."),
    lidar_model: Optional[str] = typer.Option(None, help=LIDAR_MODEL_HELP),
    clouds_out: Optional[Path] = typer.Option(None, help="Also write each revolution as PCD (sensor frame) here."),
    bag_out: Optional[Path] = typer.Option(None, help="Also write a copy of the bag with /grid/bag_to_grid added."),
    storage: Storage = typer.Option(Storage.mcap, help="Storage of --bag-out."),
    preview: bool = typer.Option(True, help="Write the PNG strip."),
    overwrite: bool = typer.Option(False, help="Replace existing grids, preview and --clouds-out (never a bag)."),
) -> None:
    """Turn any recorded bag, real ones included, into robot-centric grids (perception stack)."""
    from tqdm import tqdm

    from gapperc.bags.to_grid import bag_to_grid as run

    with tqdm(desc="scans", unit="scan", disable=None) as bar:
        r = run(bags, out, lidar_topic=lidar_topic, pose_topic=pose_topic, pose_source=pose_source.value,
                sensor_height=sensor_height, clouds_out=clouds_out, bag_out=bag_out, storage=storage.value,
                preview=preview, overwrite=overwrite, progress=bar.update, lidar_model=lidar_model)
    s = r.summary
    typer.echo(f"read {s.messages} messages from {s.lidar_topic} ({s.lidar_model or 'unknown lidar model'}; poses: "
               f"{s.pose_source}), fused {s.scans} scans")
    for line in s.assumed:
        typer.echo(f"assumed: {line}", err=True)
    for line in s.lines():
        typer.echo(f"warning: {line}", err=True)
    typer.echo(f"wrote {out} ({len(r.times)} grids)")
    if clouds_out is not None:
        typer.echo(f"wrote {clouds_out}/ ({s.scans} PCD clouds)")
    for p in r.written:
        if p != out and (clouds_out is None or Path(clouds_out) not in p.parents):
            typer.echo(f"wrote {p}")


@app.command("build-dataset")
@guarded
def build_dataset(
    spec: Path = typer.Argument(..., help="Dataset spec (TOML, see datasets/)."),
    out: Path = typer.Option(..., "--out", help="Output folder; a killed build resumes when rerun with the same spec."),
    workers: int = _workers("Worker processes rolling out episodes"),
    backend: BackendKind = typer.Option(BackendKind.local, **BACKEND),
    address: Optional[str] = typer.Option(None, **ADDRESS),
    noise_model: Optional[str] = typer.Option(None, help="The gt+noise grids' corruption: default (the fitted "
                                              "model shipped with gapperc), handset, or a `gapperc fit-noise` "
                                              "model file [default: the spec's noise_model]."),
) -> None:
    """Roll out a spec's episodes and write the dataset (zarr arrays, manifest)."""
    import dataclasses
    import time

    from tqdm import tqdm

    from gapperc.dataset import build_dataset as run
    from gapperc.dataset import load_spec

    s = load_spec(spec)
    if noise_model is not None:
        s = dataclasses.replace(s, noise_model=noise_model)
    t0 = time.perf_counter()
    with tqdm(total=s.episodes, desc="episodes", unit="ep", disable=None) as bar:
        samples = [0]

        def progress(k, n):
            samples[0] += n
            bar.update(k)
            bar.set_postfix(samples_per_s=f"{samples[0] / max(time.perf_counter() - t0, 1e-9):.0f}")

        m = run(s, out, backend=_backend(backend, workers, address), progress=progress)
    typer.echo(f"{m.episodes} episodes, {m.samples} samples -> {out}")


@app.command("fit-noise")
@guarded
def fit_noise(
    dataset: Path = typer.Argument(..., help="A dataset built with lidar grids (three_state = true also fits "
                                   "which not-free cells are unknown)."),
    out: Path = typer.Option(..., "--out", help="The model, JSON (for --noise-model)."),
    overwrite: bool = typer.Option(False, help="Replace an existing model file."),
) -> None:
    """Fit the calibrated gt+noise model from a dataset's paired GT and lidar grids."""
    from gapperc.dataset.noise_fit import fit_dataset_noise
    from gapperc.files import claim_output, write_json

    claim_output(out, inputs=[dataset], overwrite=overwrite)
    model = fit_dataset_noise(dataset)
    write_json(out, model.to_json(), indent=None)
    src = model.source
    typer.echo(f"fitted on {src['samples']} grids of {src['episodes']} episodes: blind radius "
               f"{model.reach_inner_m:g} m, expected per-cell disagreement with the lidar "
               f"{src['expected_disagreement']:.3f} -> {out}")


@app.command("noise-report")
@guarded
def noise_report(
    out: Path = typer.Option(..., "--out", help="Report folder: report.html, report.json, episodes.npz."),
    worlds: str = typer.Option("test", help="World set (train, test, smoke) or a world-set folder."),
    episodes: Optional[int] = typer.Option(None, min=1, help="Scripted episodes [default: one per world]."),
    max_steps: int = typer.Option(150, min=1, help="Steps per episode."),
    seed: int = typer.Option(3, **SEED),
    workers: int = _workers("Worker processes rolling out episodes"),
    backend: BackendKind = typer.Option(BackendKind.local, **BACKEND),
    address: Optional[str] = typer.Option(None, **ADDRESS),
    real: Optional[list[Path]] = typer.Option(None, "--real", help="A real recording (bag folder or file; repeat "
                                              "for split bags): its twin, compared and fitted (real-MODEL.json, "
                                              "named after the model found: real-vlp16.json, ...)."),
    models: Optional[list[Path]] = typer.Option(None, "--models", help="A checkpoint or registry name (aux "
                                                "regressor, selector or gap policy; repeat for more) to measure on "
                                                "each test grid source."),
    ablation: bool = typer.Option(True, help="Roll out each lidar noise source alone and each one off."),
    physics: Physics = typer.Option(Physics.nominal, **PHYSICS),
    drive: Drive = typer.Option(Drive.nominal, **DRIVE),
    overwrite: bool = typer.Option(False, help="Replace an earlier report folder."),
) -> None:
    """The perception gap: every grid source against ground truth on the same episodes, what each
    noise source costs, what the gap costs the models given, and a real recording against its
    simulated twin."""
    from tqdm import tqdm

    from gapperc.evaluate.noise_report import run_noise_report

    with tqdm(desc="episodes (every lidar setup)", unit="ep", disable=None) as bar:
        def progress(n, total):
            bar.total = total
            bar.update(n)

        path = run_noise_report(worlds, out, episodes=episodes, max_steps=max_steps, seed=seed,
                                backend=_backend(backend, workers, address), real=real, models=models or (),
                                ablation=ablation, overwrite=overwrite, progress=progress,
                                condition=_condition(physics, drive, LidarPreset.default, Preset.none, Start.nominal))
    typer.echo(f"wrote {path / 'report.html'}")


@app.command()
@guarded
def twin(
    bags: list[Path] = typer.Argument(..., help="The recording: bag folder(s) or file(s)."),
    out: Path = typer.Option(..., "--out", help="World folder to write (twin.ply, twin.json)."),
    lidar_topic: Optional[str] = typer.Option(None, help="Lidar topic [default: the first of the usual ones]."),
    pose_topic: Optional[str] = typer.Option(None, help="Pose topic of a moving recording."),
    lidar_model: Optional[str] = typer.Option(None, help=LIDAR_MODEL_HELP),
    overwrite: bool = typer.Option(False, help="Replace an earlier world folder."),
) -> None:
    """Rebuild a recording's scene as a gapperc world (its digital twin)."""
    from gapperc.evaluate.twin import twin as make_twin, twin_summary

    world, side = make_twin(bags, out, lidar_topic=lidar_topic, pose_topic=pose_topic, lidar_model=lidar_model,
                            overwrite=overwrite)
    typer.echo(f"wrote {side}: {twin_summary(world)}")


train_app = typer.Typer(help="Training: the regressor and supervised selector offline, the policies online (PPO).",
                        no_args_is_help=True)
app.add_typer(train_app, name="train")


_ARGV: list[str] = []
"""The arguments :func:`main` was called with."""


def _command() -> str:
    """The command line as typed, for the model card."""
    import shlex

    return shlex.join(["gapperc", *_ARGV])


def _train(mode, data, test_data, out, grid_source, epochs, seed, command, overwrite):
    from gapperc.learn.offline import TrainConfig, train_supervised

    cfg = TrainConfig(mode=mode, grid_source=grid_source, epochs=epochs, seed=seed)
    path, test = train_supervised(cfg, data, test_data, out, command=command, overwrite=overwrite,
                                  progress=lambda e, loss: typer.echo(f"epoch {e + 1}/{epochs}: loss {loss:.4f}"))
    for src, m in test.items():
        typer.echo(f"test {src}: width {m['width_error_cm']:.2f} cm, distance {m['marker_distance_error_m']:.3f} m, "
                   f"angle {m['marker_angle_error_deg']:.1f} deg, tau accuracy {m['tau_accuracy']:.3f}")
    typer.echo(f"wrote {path}")


@train_app.command("aux")
@guarded
def train_aux(
    data: Path = typer.Option(..., help="Training dataset folder (build-dataset output)."),
    test_data: Path = typer.Option(..., help="Test dataset folder (unseen worlds)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint stem: STEM.pt, STEM.md (model card), STEM.metrics.json."),
    grid_source: GridSource = typer.Option(GridSource.gt, help="Training grids."),
    epochs: int = typer.Option(8, min=1, help="Epochs."),
    seed: int = typer.Option(0, **SEED),
    overwrite: bool = typer.Option(False, help="Replace an existing checkpoint of that stem."),
) -> None:
    """Train the auxiliary regressor alone (w, m2_dist, m2_angle, m3_dist, m3_angle; MSE)."""
    _train("aux", data, test_data, out, grid_source.value, epochs, seed, _command(), overwrite)


def _train_online(out, config, resume, overwrite, **values) -> None:
    from tqdm import tqdm

    from gapperc.config import build_config
    from gapperc.choices import GRID_SOURCES
    from gapperc.learn.online import OnlineConfig, claim_run, train_online

    cfg = build_config(OnlineConfig, config, **values)
    claim_run(out, resume=resume, overwrite=overwrite)
    per_iteration = cfg.envs * cfg.n_steps
    bars, test_bars = [], []  # made at the first iteration and test episode, after every check has passed

    def progress(row):
        if not bars:
            if cfg.iterations * per_iteration != cfg.steps:
                typer.echo(f"training {cfg.iterations * per_iteration:,} steps: {cfg.steps:,} rounded up to whole "
                           f"iterations of {per_iteration:,} ({cfg.envs} environments x {cfg.n_steps} steps)", err=True)
            bars.append(tqdm(total=cfg.iterations * per_iteration, unit="step", dynamic_ncols=True))
        rate = row["success_recent"]
        bars[0].set_postfix_str(f"{row['steps_per_s']:.0f} steps/s, training success (sampled) "
                                f"{'-' if rate is None else f'{rate:.0%}'}", refresh=False)
        bars[0].update(row["step"] - bars[0].n)

    def test_progress(n):
        if not test_bars:
            for bar in bars:
                bar.close()
            test_bars.append(tqdm(total=len(GRID_SOURCES) * cfg.eval_episodes, unit="ep", dynamic_ncols=True,
                                  desc=f"final test on {cfg.test_worlds}"))
        test_bars[0].update(n)

    try:
        metrics = train_online(cfg, out, resume=resume, progress=progress, test_progress=test_progress,
                               command=_command())
    finally:
        for bar in bars + test_bars:
            bar.close()
    for src, m in metrics["test"].items():
        typer.echo(f"test {src}: success {m['success_rate']:.1%} over {m['n_episodes']} episodes")
    typer.echo(f"wrote {Path(out).with_suffix('.pt')} (card {Path(out).with_suffix('.md')})")


@train_app.command("gap-policy")
@guarded
def train_gap_policy(
    out: Path = typer.Option(..., "--out", help="Checkpoint stem: STEM.pt, .md, .metrics.json, .png, STEM.run/."),
    worlds: Optional[str] = typer.Option(None, help="World set trained on, a name or a folder [default: train]."),
    grid_source: Optional[str] = typer.Option(None, help="Training grids: gt (default), gt+noise, lidar or mix (the "
                                                          "three in turn across the environments)."),
    steps: Optional[int] = typer.Option(None, min=1, help="Environment steps [default: 300000]."),
    envs: Optional[int] = typer.Option(None, min=1, help="Environments stepped together [default: 16]."),
    workers: Optional[int] = typer.Option(None, min=1, help="Processes stepping them [default: 2]."),
    seed: Optional[int] = typer.Option(None, **CONFIG_SEED),
    test_episodes: Optional[int] = typer.Option(None, min=1, help="Episodes of each test, per grid source "
                                                "[default: 30]."),
    resume: bool = typer.Option(False, help="Continue the run of that stem from its last checkpoint."),
    config: Optional[Path] = typer.Option(None, help="TOML of OnlineConfig keys (gapperc/learn/online.py)."),
    overwrite: bool = typer.Option(False, help="Replace an existing checkpoint (and run) of that stem."),
) -> None:
    """Train the gap behaviour policy with PPO on GapBehaviour-v0 (world m2 to m3, through the gap)."""
    _train_online(out, config, resume, overwrite, task="gap", grid_source=grid_source, seed=seed, worlds=worlds,
                  steps=steps, envs=envs, workers=workers, eval_episodes=test_episodes)


@app.command("evaluate-policy")
@guarded
def evaluate_policy(
    checkpoint: Path = typer.Argument(..., help="A policy checkpoint (train gap-policy / train selector --rl) or a "
                                                "model's name (`gapperc models`)."),
    worlds: str = typer.Option("test", help="World set (a name or a folder)."),
    grid_source: str = typer.Option("gt", help="Grids the policy sees: gt, gt+noise or lidar."),
    episodes: int = typer.Option(30, min=1, help="Episodes (episode k on world k mod the set's size)."),
    seed: int = typer.Option(0, **SEED),
    workers: int = _workers("Processes"),
    backend: BackendKind = typer.Option(BackendKind.local, **BACKEND),
    address: Optional[str] = typer.Option(None, **ADDRESS),
    gap_policy: Optional[Path] = typer.Option(None, help="Selector: the gap policy underneath, a checkpoint or "
                                                     "registry name (default: its own)."),
    stack: Optional[str] = typer.Option(None, help="Selector: the behaviour stack, stack or go_to_goal (default: "
                                                    "its own)."),
    sampled: bool = typer.Option(False, "--sampled", help="Actions drawn from the policy (seeded per episode) "
                                                         "instead of its mean or most likely τ."),
    physics: Physics = typer.Option(Physics.nominal, **PHYSICS),
    drive: Drive = typer.Option(Drive.nominal, **DRIVE),
    noise: LidarPreset = typer.Option(LidarPreset.default, **NOISE),
    odometry: Preset = typer.Option(Preset.none, **ODOMETRY),
    start: Start = typer.Option(Start.nominal, **START),
    suite: Optional[Suite] = typer.Option(None, help="Run a fixed matrix of conditions instead (each alone, then all "
                                          "together): needs --out, writes suite.json and report.html."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write DIR/episodes.csv and DIR/summary.json "
                                                           "(with --suite: DIR/suite.json and DIR/report.html)."),
    overwrite: bool = typer.Option(False, help="Replace an earlier --out folder."),
) -> None:
    """Roll a trained policy out (deterministic actions unless --sampled) under one condition, or
    a suite of them: a summary on stderr, one JSON line of the whole result on stdout."""
    import json

    from tqdm import tqdm

    from gapperc.errors import ConfigError
    from gapperc.files import claim_output, strict_json
    from gapperc.learn.policy_eval import evaluate_policy as run
    from gapperc.learn.policy_eval import summary_lines, write_episodes
    from gapperc.sim.conditions import Condition
    from gapperc.sim.conditions import suite as suite_conditions
    from gapperc.world import world_set

    condition = _condition(physics, drive, noise, odometry, start)
    suite = suite.value if suite is not None else None
    if suite is not None:
        if out is None:
            raise ConfigError("--suite writes a folder: give --out DIR")
        if condition != Condition():
            raise ConfigError("--suite sets every condition itself: leave out --physics, --drive, --noise, "
                              "--odometry and --start")
        n_conditions = len(suite_conditions(suite))
    if out is not None:
        claim_output(out, overwrite=overwrite, folder=True, what="--out")
    kw = dict(worlds=world_set(worlds), grid_source=grid_source, episodes=episodes, seed=seed,
              backend=_backend(backend, workers, address), gap_policy=str(gap_policy) if gap_policy else None,
              stack=stack, sampled=sampled)
    if suite is not None:
        from gapperc.evaluate.robustness import run_suite, suite_lines, write_suite

        with tqdm(total=episodes * n_conditions, desc=f"suite {suite}", unit="ep", disable=None) as bar:
            res = run_suite(checkpoint, suite, progress=bar.update, **kw)
        for line in suite_lines(res):
            typer.echo(line, err=True)
        write_suite(res, out)
        typer.echo(f"wrote {out}/ (suite.json, report.html)", err=True)
        typer.echo(json.dumps(strict_json(res), allow_nan=False))
        return
    with tqdm(total=episodes, desc="episodes", unit="ep", disable=None) as bar:
        res = run(checkpoint, condition=condition, progress=bar.update, **kw)
    for line in summary_lines(res):
        typer.echo(line, err=True)
    if out is not None:
        write_episodes(res, out)
        typer.echo(f"wrote {out}/ (episodes.csv, summary.json)", err=True)
    typer.echo(json.dumps(strict_json(res), allow_nan=False))


@train_app.command("selector")
@guarded
def train_selector(
    data: Optional[Path] = typer.Option(None, help="Training dataset folder (--supervised)."),
    test_data: Optional[Path] = typer.Option(None, help="Test dataset folder, unseen worlds (--supervised)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint stem."),
    supervised: bool = typer.Option(True, "--supervised/--rl",
                                    help="The paper's supervised baseline, or PPO on BehaviourSelection-v0."),
    grid_source: Optional[str] = typer.Option(None, help="Training grids: gt (default), gt+noise, lidar (--rl also: "
                                                          "mix)."),
    epochs: int = typer.Option(8, min=1, help="Epochs (--supervised)."),
    seed: Optional[int] = typer.Option(None, **CONFIG_SEED),
    aux: Optional[bool] = typer.Option(None, "--aux/--no-aux",
                                       help="--rl: train the auxiliary head jointly (default), or the ablation."),
    gap_policy: Optional[Path] = typer.Option(None, help="--rl: gap policy underneath, a checkpoint or registry "
                                                     "name (default: the scripted one)."),
    stack: Optional[str] = typer.Option(None, help="--rl: behaviour stack underneath, stack (Hybrid A*, default) or "
                                                    "go_to_goal."),
    overwrite: bool = typer.Option(False, help="Replace an existing checkpoint (and run) of that stem."),
    worlds: Optional[str] = typer.Option(None, help="--rl: world set trained on [default: train]."),
    steps: Optional[int] = typer.Option(None, min=1, help="--rl: environment steps [default: 300000]."),
    envs: Optional[int] = typer.Option(None, min=1, help="--rl: environments stepped together [default: 16]."),
    workers: Optional[int] = typer.Option(None, min=1, help="--rl: processes stepping them [default: 2]."),
    test_episodes: Optional[int] = typer.Option(None, min=1, help="--rl: episodes of each test, per grid source "
                                                "[default: 30]."),
    resume: bool = typer.Option(False, help="--rl: continue the run of that stem from its last checkpoint."),
    config: Optional[Path] = typer.Option(None, help="--rl: TOML of OnlineConfig keys (gapperc/learn/online.py)."),
) -> None:
    """Train the selector: on the τ label (MSE) with the auxiliary loss, or online with PPO (--rl)."""
    from gapperc.errors import ConfigError

    if not supervised:
        _train_online(out, config, resume, overwrite, task="selector", grid_source=grid_source, seed=seed, aux=aux,
                      gap_policy=str(gap_policy) if gap_policy else None, stack=stack, worlds=worlds, steps=steps,
                      envs=envs, workers=workers, eval_episodes=test_episodes)
        return
    if data is None or test_data is None:
        raise ConfigError("--supervised training needs --data and --test-data")
    from gapperc.choices import values

    grid_source = grid_source or "gt"
    if grid_source not in values(GridSource):
        raise ConfigError(f"unknown grid source {grid_source!r}; known: {', '.join(values(GridSource))}")
    _train("selector", data, test_data, out, grid_source, epochs, 0 if seed is None else seed, _command(), overwrite)


@app.command()
@guarded
def evaluate(
    out: Path = typer.Option(..., "--out", help="Output folder: trials.csv, summary.json, table.md, report.html."),
    modes: str = typer.Option("stack,manual,auto", help="Comma-separated modes: stack, manual, auto."),
    worlds: str = typer.Option("test", help="World sets, comma-separated (test, narrow, sweep, ... or folders)."),
    grid_source: GridSource = typer.Option(GridSource.lidar, help="Grids the stack and the policies see."),
    trials: int = typer.Option(30, min=1, help="Trials per mode (trial k on world k mod the set's size)."),
    seed: int = typer.Option(0, **SEED),
    workers: int = _workers("Processes running trials"),
    backend: BackendKind = typer.Option(BackendKind.local, **BACKEND),
    address: Optional[str] = typer.Option(None, **ADDRESS),
    gap_policy: Optional[str] = typer.Option(None, help="Gap policy: a checkpoint, a registry name (`gapperc "
                                                        "models`; a grid source names its recommended one), or "
                                                        "'scripted' [default: the recommended one for --grid-source]."),
    selector: Optional[str] = typer.Option(None, help="Selector for auto, a checkpoint or registry name [default: "
                                                      "the recommended one for --grid-source]."),
    time_limit: float = typer.Option(90.0, callback=positive, help="Seconds a trial may take."),
    stall: float = typer.Option(30.0, callback=positive, help="Seconds without progress after which it gives up."),
    refuse_after: float = typer.Option(10.0, min=0, callback=finite,
                                       help="Seconds the gap behaviour may run without progress before it backs out "
                                            "and refuses the gap (0: never, as in the paper)."),
    physics: Physics = typer.Option(Physics.nominal, **PHYSICS),
    drive: Drive = typer.Option(Drive.nominal, **DRIVE),
    noise: LidarPreset = typer.Option(LidarPreset.default, **NOISE),
    odometry: Preset = typer.Option(Preset.none, **ODOMETRY),
    start: Start = typer.Option(Start.nominal, **START),
    overwrite: bool = typer.Option(False, help="Replace an earlier evaluation folder."),
) -> None:
    """The paper's Table I: paired trials of the behaviour stack, manual and autonomous selection."""
    from tqdm import tqdm

    from gapperc.evaluate.table1 import write_evaluation
    from gapperc.evaluate.trials import EvalConfig

    cfg = EvalConfig(modes=tuple(m.strip() for m in modes.split(",") if m.strip()), worlds=worlds,
                     grid_source=grid_source.value, trials=trials, seed=seed, gap_policy=gap_policy,
                     selector=str(selector) if selector else None, time_limit_s=time_limit, stall_s=stall,
                     refuse_after_s=refuse_after or None,
                     condition=_condition(physics, drive, noise, odometry, start))
    bars = []  # made when the first trial ends, after every check has passed

    def progress(n):
        if not bars:
            bars.append(tqdm(total=len(cfg.modes) * cfg.trials, unit="trial", dynamic_ncols=True))
        bars[0].update(n)

    try:
        summary = write_evaluation(cfg, out, backend=_backend(backend, workers, address), overwrite=overwrite,
                                   progress=progress)
    finally:
        for bar in bars:
            bar.close()
    for mode, s in summary["modes"].items():
        typer.echo(f"{mode}: success {s['success_rate']:.1%} over {s['trials']} trials, mean time "
                   f"{s['mean_time_s']:.1f} s, causes {s['causes']}")
    typer.echo(f"wrote {out}/ (trials.csv, summary.json, table.md, report.html)")


models_app = typer.Typer(help="The committed models: `gapperc models` lists them, `gapperc models show NAME` "
                              "prints one's card.", invoke_without_command=True)
app.add_typer(models_app, name="models")


@models_app.callback()
def models(ctx: typer.Context) -> None:
    """List the registry: every committed model, its role, grid source and figures; * marks the
    recommended one of each role for each grid source."""
    if ctx.invoked_subcommand is None:
        from gapperc.learn.registry import listing

        for line in listing():
            typer.echo(line)


@models_app.command("show")
@guarded
def models_show(name: str = typer.Argument(..., help="A model's name, as `gapperc models` lists it.")) -> None:
    """Print a model's registry entry and its model card."""
    from gapperc.learn.registry import show

    typer.echo(show(name), nl=False)


@app.command()
@guarded
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Output folder."),
    overwrite: bool = typer.Option(False,
                                   help="Replace the folder of an earlier demo (never one gapperc did not write)."),
) -> None:
    """The main job on the embedded default (the smoke world set), end to end."""
    from gapperc.evaluate.demo import run_demo

    for p in run_demo(out, overwrite=overwrite):
        typer.echo(f"wrote {p}")


def _usage_errors() -> tuple[type, ...]:
    """Click's usage-error base: typer's own fork of click (typer >= 0.26) or click itself."""
    errors = [e for e in (getattr(typer, "TyperException", None),) if e is not None]
    try:
        import click

        errors.append(click.exceptions.ClickException)
    except ImportError:
        pass
    return tuple(errors)


def main(argv: list[str] | None = None) -> int:
    """The entry point (``argv`` defaults to the command line): usage errors as one line and exit
    status 2; SIGTERM and Ctrl-C end the run through the same clean-up as an error (temporaries
    removed, workers stopped)."""
    from gapperc.signals import ending_promptly

    _ARGV[:] = sys.argv[1:] if argv is None else [str(a) for a in argv]
    with ending_promptly():
        try:
            code = app(args=argv, standalone_mode=False, prog_name="gapperc")
        except _usage_errors() as err:
            if type(err).__name__ == "NoArgsIsHelpError":  # bare `gapperc`: its help was printed
                return 2
            typer.echo(f"gapperc: error: {err.format_message()}", err=True)
            return getattr(err, "exit_code", 2) or 2
        except (KeyboardInterrupt, typer.Abort):
            code = 130
    if code == 130:  # typer turns Ctrl-C into exit status 130
        typer.echo("gapperc: interrupted", err=True)
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
