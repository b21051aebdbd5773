"""The simulator held against a real recording: the same sensor fired from the same place in the
recording's twin, compared beam by beam, and the noise parameters real data can fix fitted.

Beams pair by range-image pixel (laser, azimuth bin of one firing cycle), per revolution. What is
compared: the return fraction per laser (ray drop), the range noise revolution against revolution
(the sensor's own noise, free of any reconstruction error) and the residual to the twin's surface
(noise plus reconstruction error), second returns (dual mode: mixed pixels at depth edges),
intensity, point density, chamfer distance, and the grids both give.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from gapperc.evaluate.twin import Recording, Revolutions, TwinConfig, chamfer, load_recording, reconstruct
from gapperc.sensors.lidar import LidarSimulator
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.noise import NoiseConfig, fitted_preset_name, preset
from gapperc.world.world import World

RANGE_BANDS_M = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0, np.inf)
RANGE_RESOLUTION_M = 0.002
SAME_SURFACE_M = 0.2
"""Paired ranges further apart than this are different surfaces, not noise."""
DROP_RATES = np.linspace(0.0, 0.6, 61)
DROP_RANGES_M = (np.inf, 300.0, 150.0, 80.0, 40.0, 20.0)
DROP_GRAZING = (0.0, 0.02, 0.05, 0.1, 0.2, 0.4)
DIVERGENCE_SCALES = (0.25, 0.5, 1.0, 2.0)
MERGE_DISTANCES_M = (0.6, 1.0, 1.5, 2.0)


def _robust_sigma(x: np.ndarray) -> float:
    """The standard deviation of ``x`` within 3 MAD-sigmas of its median (the MAD alone would move
    in steps of the sensor's 2 mm range resolution)."""
    if not len(x):
        return float("nan")
    dev = np.abs(x - np.median(x))
    s = max(1.4826 * float(np.median(dev)), RANGE_RESOLUTION_M)
    return float(np.std(x[dev <= 3 * s]))


def _cast(world: World, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (n,) to the first surface of ``world`` and the incidence cosine (n,) along rays."""
    import open3d as o3d

    from gapperc.world.measure import raycasting_scene

    scene = raycasting_scene(world)
    ans = scene.cast_rays(o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32)))
    t = ans["t_hit"].numpy().astype(np.float64)
    cos = np.abs((ans["primitive_normals"].numpy() * dirs).sum(1))
    return t, cos


def measure(revs: Revolutions, world: World) -> dict:
    """Every figure of one set of revolutions (real or simulated) on its own."""
    L, B, n = revs.n_lasers, revs.n_bins, len(revs.pix)
    images = [revs.first(k) for k in range(n)]
    returned = np.array([(c > 0).reshape(L, B).mean(1) for _, c in images])  # (n, L)
    second = revs.second_return_fraction()
    diffs = []
    for k in range(n - 1):
        a, b = images[k][0], images[k + 1][0]
        d = b - a
        diffs.append(d[np.isfinite(d) & (np.abs(d) < SAME_SURFACE_M)])
    rev_sigma = [_robust_sigma(d) / np.sqrt(2) for d in diffs]
    x, o, r = np.concatenate(revs.xyz), np.concatenate(revs.org), np.concatenate(revs.rng)
    ring = np.concatenate(revs.pix) // B
    t_hit, _ = _cast(world, o, (x - o) / np.maximum(r, 1e-9)[:, None])
    res = r - t_hit
    on = np.isfinite(res) & (np.abs(res) < SAME_SURFACE_M)
    sig = _robust_sigma(res[on])
    bias = [float(np.median(res[on & (ring == j)])) if np.any(on & (ring == j)) else None for j in range(L)]
    inten = np.concatenate(revs.intensity)
    band = [int(((r >= lo) & (r < hi)).sum()) / n for lo, hi in zip(RANGE_BANDS_M[:-1], RANGE_BANDS_M[1:])]
    return {
        "revolutions": n,
        "points_per_revolution": float(np.mean([len(p) for p in revs.pix])),
        "return_fraction_by_ring": returned.mean(0).tolist(),
        "return_fraction_by_ring_sd": returned.std(0).tolist(),
        "second_return_fraction": float(second.mean()),
        "range_sigma_rev_m": float(np.nanmean(rev_sigma)) if rev_sigma else None,
        "range_sigma_rev_each_m": rev_sigma,
        "residual_sigma_m": sig,
        "residual_bias_by_ring_m": bias,
        "residual_p99_m": float(np.percentile(np.abs(res[np.isfinite(res)]), 99)) if np.isfinite(res).any() else None,
        "residual_tail_fraction": float(np.mean(np.abs(res[on]) > 3 * sig)) if on.any() else None,
        "unexplained_fraction": float(1 - on.mean()),
        "intensity_percentiles": np.percentile(inten, np.arange(1, 100)).tolist() if len(inten) else [],
        "points_by_range_band": band,
    }


def compare(real: Revolutions, real_m: dict, sim: Revolutions, sim_m: dict, grids: tuple) -> dict:
    """Simulated against real: the paired figures."""
    rr = [chamfer(real.xyz[k], real.xyz[k + 1]) for k in range(len(real.xyz) - 1)]
    sr = [chamfer(sim.xyz[k % len(sim.xyz)], real.xyz[k]) for k in range(len(real.xyz))]
    ret = np.abs(np.subtract(sim_m["return_fraction_by_ring"], real_m["return_fraction_by_ring"]))
    q = np.abs(np.subtract(sim_m["intensity_percentiles"], real_m["intensity_percentiles"]))
    from gapperc.grid import FREE, OCCUPIED, UNKNOWN
    from gapperc.perception.metrics import scores

    g_real, g_sim = grids
    known = (g_real != UNKNOWN) | (g_sim != UNKNOWN)
    return {
        "return_rate_error_pts": float(100 * ret.mean()),
        "return_rate_error_by_ring_pts": (100 * ret).tolist(),
        "range_sigma_real_m": real_m["range_sigma_rev_m"],
        "range_sigma_sim_m": sim_m["range_sigma_rev_m"],
        "residual_sigma_real_m": real_m["residual_sigma_m"],
        "residual_sigma_sim_m": sim_m["residual_sigma_m"],
        "second_return_fraction_real": real_m["second_return_fraction"],
        "second_return_fraction_sim": sim_m["second_return_fraction"],
        "intensity_quantile_error": float(q.mean()) if len(q) else None,
        "density_ratio_by_band": [s / r if r else None for s, r in zip(sim_m["points_by_range_band"],
                                                                         real_m["points_by_range_band"])],
        "chamfer_real_real_m": float(np.mean(rr)) if rr else None,
        "chamfer_sim_real_m": float(np.mean(sr)),
        "grid_occupied_iou": _nan_none(scores((g_sim == OCCUPIED) & known, (g_real == OCCUPIED) & known).iou),
        "grid_free_iou": _nan_none(scores((g_sim == FREE) & known, (g_real == FREE) & known).iou),
    }


def _nan_none(v):
    return None if v is None or not np.isfinite(v) else float(v)


def simulate(world: World, sensor: SensorConfig, noise: NoiseConfig, rec: Recording, seed: int = 0):
    """The recording's revolutions simulated in its twin: as many, from the same poses."""
    sim = LidarSimulator(world, sensor, noise, seed=seed, self_occlusion=False)
    n = len(rec.data.scans)
    traj = rec.data.trajectory
    t0 = float(traj.times[0]) if not rec.static else 0.0
    return sim.simulate(traj, n * sensor.revolution_s, t_start=t0)


def last_grid(scans, trajectory, sensor: SensorConfig) -> np.ndarray:
    """The three-state grid (80, 80) the perception stack fuses from ``scans``, at the last pose."""
    from gapperc.perception.run import fuse_scans

    return fuse_scans(scans, trajectory, sensor=sensor).states[-1]


def fit_noise(rec: Recording, world: World, real_m: dict, base: NoiseConfig) -> tuple[NoiseConfig, dict]:
    """The NoiseConfig the recording fixes, with the standard error of each fitted value over
    revolutions (or pairs of them): range σ from revolution against revolution, drop against range
    and incidence by maximum likelihood on the beams the twin says meet a surface, and beam
    divergence with the merge distance by matching the share of second returns."""
    sensor, revs = rec.data.sensor, rec.revs
    sig = real_m["range_sigma_rev_each_m"]
    fitted = {"range_sigma": float(np.mean(sig)), "range_bias_sigma": 0.0}
    unc = {"range_sigma": float(np.std(sig) / np.sqrt(max(len(sig), 1)))}
    # drop: each pixel's central ray in the twin; the beams that meet it, returned or not, per revolution
    m = sensor.lidar
    B = revs.n_bins
    laser = m.laser_of_ring
    el = np.deg2rad(m.elevation_deg[laser])[:, None]
    az = (np.arange(B) + 0.5) / B * 2 * np.pi + np.deg2rad(m.azimuth_offset_deg[laser])[:, None]
    dv = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], -1)
    rot, origin = sensor.base_from_velodyne(np.zeros(1))
    dirs = (dv.reshape(-1, 3) @ rot[0].T)
    t_hit, cos = _cast(world, np.broadcast_to(origin[0], dirs.shape), dirs)
    meets = np.isfinite(t_hit) & (t_hit <= sensor.range_max) & (t_hit >= sensor.range_min)
    returned = [(revs.nearest(k)[1] > 0)[meets] for k in range(len(revs.pix))]
    per_rev = [_fit_drop(t_hit[meets], cos[meets], y) for y in returned]
    allrev = _fit_drop(np.tile(t_hit[meets], len(returned)), np.tile(cos[meets], len(returned)),
                       np.concatenate(returned))
    for j, key in enumerate(("drop_rate", "drop_range", "drop_grazing")):
        fitted[key] = allrev[j]
        vals = np.array([p[j] for p in per_rev], float)
        unc[key] = float(np.std(vals) / np.sqrt(len(vals))) if np.all(np.isfinite(vals)) else None
    unc["drop_grid"] = {"drop_rate_step": float(DROP_RATES[1] - DROP_RATES[0]),
                        "drop_range_m": [None if not np.isfinite(r) else r for r in DROP_RANGES_M],
                        "drop_grazing": list(DROP_GRAZING)}
    # divergence and merge distance: the share of second returns (dual mode only)
    if sensor.return_mode == "dual":
        target = real_m["second_return_fraction"]
        best = None
        for scale in DIVERGENCE_SCALES:
            for md in MERGE_DISTANCES_M:
                cfg = base.replace(**fitted, divergence=(base.divergence[0] * scale, base.divergence[1] * scale),
                                   merge_distance=md)
                one = LidarSimulator(world, sensor, cfg, seed=0, self_occlusion=False).simulate(
                    rec.data.trajectory, sensor.revolution_s)
                frac = float(Revolutions.of_scans(one, rec.data.trajectory, sensor).second_return_fraction().mean())
                err = abs(frac - target)
                if best is None or err < best[0] - 1e-12:
                    best = (err, scale, md)
        fitted["divergence"] = (base.divergence[0] * best[1], base.divergence[1] * best[1])
        fitted["merge_distance"] = best[2]
        unc["divergence_scale_grid"] = list(DIVERGENCE_SCALES)
        unc["merge_distance_grid_m"] = list(MERGE_DISTANCES_M)
    return base.replace(**fitted), unc


def _fit_drop(t: np.ndarray, cos: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Maximum-likelihood (drop_rate, drop_range, drop_grazing) of the simulator's keep model
    P = (1 - a) exp(-(r / R)^2) (1 - exp(-cos / g)) over the grid of candidates."""
    if not len(y):
        return float("nan"), float("nan"), float("nan")
    best = None
    for R in DROP_RANGES_M:
        fr = np.exp(-(t / R) ** 2) if np.isfinite(R) else np.ones_like(t)
        for g in DROP_GRAZING:
            fg = 1.0 - np.exp(-cos / g) if g > 0 else np.ones_like(t)
            p = np.clip((1.0 - DROP_RATES[:, None]) * (fr * fg)[None, :], 1e-9, 1 - 1e-9)
            ll = (y * np.log(p) + (~y) * np.log1p(-p)).sum(1)
            i = int(np.argmax(ll))
            if best is None or ll[i] > best[0] + 1e-9:
                best = (ll[i], float(DROP_RATES[i]), float(R), float(g))
    return best[1], best[2], best[3]


def _preset_doc(noise: NoiseConfig, unc: dict, rec: Recording, bag: str) -> dict:
    d = asdict(noise)
    d["divergence"] = list(d["divergence"])
    d["range_bias"] = list(d["range_bias"])
    d["drop_range"] = None if not np.isfinite(d["drop_range"]) else d["drop_range"]
    return {"noise": {k: v for k, v in d.items() if v is not None}, "uncertainty": unc,
            "source": {"bag": bag, "lidar_model": rec.data.summary.lidar_model,
                       "return_mode": rec.data.summary.return_mode, "revolutions": len(rec.revs.pix)},
            "fitted_by": "gapperc noise-report --real"}


def real_comparison(paths, *, config: TwinConfig = TwinConfig(), before: str = "default", seed: int = 0,
                    progress=None) -> tuple[dict, dict, World]:
    """The whole comparison of a recording: its twin, the sensor simulated in it under the preset
    ``before`` and under the fitted noise. Returns the report's ``real`` section, the fitted preset
    document and the twin."""
    paths = [Path(p) for p in paths]
    rec = load_recording(paths, config=config)
    world = reconstruct(rec, config)
    sensor, traj = rec.data.sensor, rec.data.trajectory
    real = rec.revs
    real_m = measure(real, world)
    g_real = last_grid(rec.data.scans, traj, sensor)
    base = preset(before)
    fitted, unc = fit_noise(rec, world, real_m, base)
    out = {}
    for name, noise in (("before", base), ("after", fitted)):
        scans = simulate(world, sensor, noise, rec, seed)
        sim = Revolutions.of_scans(scans, traj, sensor)
        sim_m = measure(sim, world)
        out[name] = {"noise": "preset " + before if name == "before" else "fitted",
                     **compare(real, real_m, sim, sim_m, (g_real, last_grid(scans, traj, sensor))),
                     "sim": sim_m}
        if progress is not None:
            progress(1)
    keys = ("return_rate_error_pts", "range_sigma_real_m", "range_sigma_sim_m", "chamfer_sim_real_m",
            "chamfer_real_real_m", "residual_sigma_real_m", "residual_sigma_sim_m", "second_return_fraction_real",
            "second_return_fraction_sim",
            "intensity_quantile_error", "grid_occupied_iou", "grid_free_iou")
    section = {k: {"before": out["before"][k], "after": out["after"][k]} for k in keys}
    bag = section_bag(paths)
    section.update({
        "bag": bag, "bag_path": str(paths[0]),
        "lidar_model": rec.data.summary.lidar_model, "return_mode": rec.data.summary.return_mode,
        "rpm": sensor.rpm, "revolutions": len(real.pix), "static": rec.static,
        "twin_faces": int(len(world.mesh.faces)),
        "real": real_m, "before": out["before"], "after": out["after"],
        "fitted": _preset_doc(fitted, unc, rec, bag),
        "preset_name": fitted_preset_name(rec.data.summary.lidar_model),
        "goals": goals(out["after"]),
    })
    return section, section["fitted"], world


def section_bag(paths) -> str:
    return ", ".join(Path(p).name for p in paths)


def goals(after: dict) -> dict:
    """The issue's goals after the fit, each with its figure."""
    s_r, s_s = after["range_sigma_real_m"], after["range_sigma_sim_m"]
    rr = after["chamfer_real_real_m"]
    return {
        "return_rate_error_le_5_pts": bool(after["return_rate_error_pts"] <= 5),
        "range_sigma_within_20_pct": bool(s_r and s_s is not None and abs(s_s - s_r) <= 0.2 * s_r),
        "chamfer_le_1_5_real_real": bool(rr is not None and after["chamfer_sim_real_m"] <= 1.5 * rr),
    }

