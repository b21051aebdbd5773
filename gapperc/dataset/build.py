"""``gapperc build-dataset``: roll out a spec's episodes in parallel, store them in zarr.

Layout of ``OUT/``: ``episodes/ep_NNNNN.npz`` (one finished episode each, written atomically:
a killed build restarts from what is there and loses nothing), then ``data.zarr`` (one array
per field, all steps of all episodes in episode order, chunked by 256 steps, zstd-compressed)
and ``manifest.json`` (spec, versions, counts, seeds, split, sha256 of every array). The split
is by world: the spec's world set decides it, never the step.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc.dataset.episode import FIELDS, episode_seed, rollout
from gapperc.dataset.spec import DatasetSpec
from gapperc.errors import ConfigError
from gapperc.files import atomic_output, sweep_stale, write_json

FORMAT = "gapperc-dataset-1"
CHUNK = 256


def _worlds(spec: DatasetSpec):
    from gapperc.world import SETS, load_world_set, make_world_set

    return make_world_set(spec.world_set) if spec.world_set in SETS else load_world_set(spec.world_set)


def _episode_job(args):
    spec_dict, index, out = args
    spec = DatasetSpec(**spec_dict)
    path = Path(out) / "episodes" / f"ep_{index:05d}.npz"
    if path.exists():
        n = _finished_length(path)
        if n is not None:
            return index, n
        path.unlink()  # damaged (a disk error, a hand edit): roll the episode out again
    ep = rollout(spec, index, _worlds(spec))
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **ep)
    return index, len(ep["step"])


def _finished_length(path: Path) -> int | None:
    """Steps of a finished episode file, None if it is damaged or incomplete."""
    try:
        with np.load(path) as ep:
            n = int(ep["step"].shape[0])
            for k, (shape, dtype) in FIELDS.items():
                a = ep[k]
                if a.shape != (n, *shape) or a.dtype != np.dtype(dtype):
                    return None
        return n
    except Exception:  # noqa: BLE001  numpy and zipfile raise many types for a damaged file
        return None


def _die_with_parent() -> None:
    """Worker initializer: the kernel kills this worker when the build's main process dies, however
    it dies (``kill -9`` included), so no worker outlives its build."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle


def _check_out(out: Path, spec: DatasetSpec) -> None:
    """An output folder is new, or a build of this very spec (to resume or redo)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: is a file; a dataset is a folder")
    if not out.exists() or not any(out.iterdir()):
        return
    meta = out / "spec.json"
    if not meta.is_file():
        raise ConfigError(f"{out}: exists and holds something else than a gapperc dataset; choose a new --out")
    try:
        same = json.loads(meta.read_text()) == json.loads(json.dumps(spec.to_dict()))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{meta}: unreadable ({err}); choose a new --out") from err
    if not same:
        raise ConfigError(f"{out}: holds a dataset of another spec; choose a new --out (nothing was overwritten)")


@dataclass(frozen=True, eq=False)
class BuiltDataset:
    """A finished dataset: its folder, counts and ``manifest`` (the parsed ``manifest.json``)."""

    path: Path
    episodes: int
    samples: int
    manifest: dict


def build_dataset(spec: DatasetSpec, out: str | os.PathLike, *, workers: int = 1, progress=None) -> BuiltDataset:
    """Build (or finish) the dataset of ``spec`` in ``out``."""
    import multiprocessing as mp

    import zarr
    from zarr.codecs import BloscCodec

    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    _check_out(out, spec)
    _worlds(spec)  # a world set that does not load fails before anything is written
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    for i in range(spec.episodes):  # what killed runs left: their temporaries
        sweep_stale(out / "episodes" / f"ep_{i:05d}.npz")
    write_json(out / "spec.json", spec.to_dict())
    jobs = [(spec.to_dict(), i, str(out)) for i in range(spec.episodes)]
    lengths = {}
    if workers > 1:
        # a Pool, not an executor: leaving the block (an error, Ctrl-C, SIGTERM) terminates the workers
        with mp.get_context("fork").Pool(workers, initializer=_die_with_parent) as pool:
            for i, n in pool.imap(_episode_job, jobs, chunksize=1):
                lengths[i] = n
                if progress is not None:
                    progress(1, n)
    else:
        for job in jobs:
            i, n = _episode_job(job)
            lengths[i] = n
            if progress is not None:
                progress(1, n)
    # consolidate, in episode order, into a fresh store renamed into place
    shutil.rmtree(out / ".data.zarr.tmp", ignore_errors=True)  # an earlier version's temporary
    total = sum(lengths.values())
    digests = {k: hashlib.sha256() for k in FIELDS}
    final = out / "data.zarr"
    with atomic_output(final, folder=True) as tmp:
        root = zarr.open_group(tmp, mode="w", zarr_format=3)
        arrays = {k: root.create_array(k, shape=(total, *shape), dtype=dtype, chunks=(CHUNK, *shape),
                                       compressors=BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle"))
                  for k, (shape, dtype) in FIELDS.items()}
        start = 0
        for i in range(spec.episodes):
            with np.load(out / "episodes" / f"ep_{i:05d}.npz") as ep:
                n = ep["step"].shape[0]
                for k in FIELDS:
                    arrays[k][start:start + n] = ep[k]
                    digests[k].update(np.ascontiguousarray(ep[k]).tobytes())
            start += n
    manifest = {
        "format": FORMAT, "spec": spec.to_dict(), "versions": _versions(), "episodes": spec.episodes,
        "samples": total, "episode_lengths": [lengths[i] for i in range(spec.episodes)],
        "episode_seeds": [episode_seed(spec, i) for i in range(spec.episodes)],
        "split": {"world_set": spec.world_set,
                  "worlds": sorted({int(v) for v in np.asarray(zarr.open_array(final / 'world'))})},
        "fields": {k: {"shape": list(s), "dtype": np.dtype(d).name} for k, (s, d) in FIELDS.items()},
        "sha256": {k: d.hexdigest() for k, d in digests.items()},
    }
    write_json(out / "manifest.json", manifest)
    return BuiltDataset(out, spec.episodes, total, manifest)


def _versions() -> dict:
    import gapperc

    return {"gapperc": gapperc.__version__, "numpy": np.__version__}
