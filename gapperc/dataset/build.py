"""``gapperc build-dataset``: roll out a spec's episodes in parallel, store them in zarr.

Layout of ``OUT/``: ``episodes/ep_NNNNN.npz`` (one finished episode each, rolled out by a worker
anywhere, local or on a Ray cluster, and written atomically here: a killed build restarts from what
is there and loses nothing), then ``data.zarr`` (one array
per field, all steps of all episodes in episode order, chunked by 256 steps, zstd-compressed)
and ``manifest.json`` (spec, versions, counts, seeds, split, sha256 of every array). The split
is by world: the spec's world set decides it, never the step.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc.dataset.episode import FIELDS, episode_seed, rollout_task, set_worlds
from gapperc.dataset.spec import DatasetSpec
from gapperc.errors import ConfigError
from gapperc.files import atomic_output, check_not_input, sweep_stale, write_json
from gapperc.parallel import Backend, connected, run_tasks
from gapperc.sim.grid_source import make_noise_model

FORMAT = "gapperc-dataset-1"
CHUNK = 256


def _worlds(spec: DatasetSpec):
    from gapperc.world import world_set

    return world_set(spec.world_set)


def _episode_task(job: tuple[dict, int]) -> tuple[int, bytes]:
    """Episode ``index`` of the spec: its steps and the bytes of its ``.npz`` (the driver writes it)."""
    import io

    ep = rollout_task(job)
    buf = io.BytesIO()
    np.savez(buf, **ep)
    return len(ep["step"]), buf.getvalue()


def _episode_path(out: Path, index: int) -> Path:
    return out / "episodes" / f"ep_{index:05d}.npz"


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


LOCK = ".build.lock"
"""The file in ``OUT/`` that a running build holds an exclusive lock on."""


def step_bytes() -> int:
    """Bytes of one step of every field, uncompressed (as an episode file holds it)."""
    return sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize for shape, dtype in FIELDS.values())


def _check_size(spec: DatasetSpec, out: Path) -> None:
    """Refuse, before any work, a spec whose episodes could not fit on the disk of ``out``."""
    need = spec.episodes * spec.max_steps * step_bytes()
    where = next(p for p in (out, *out.parents) if p.exists())
    free = shutil.disk_usage(where).free
    if need > free:
        raise ConfigError(f"{spec.episodes:,} episodes of up to {spec.max_steps:,} steps need up to "
                          f"{need / 1e9:.3g} GB on disk, and {where} has {free / 1e9:.3g} GB free; "
                          "build fewer episodes")


@contextmanager
def _build_lock(out: Path) -> Iterator[None]:
    """An exclusive lock on ``OUT/.build.lock`` while this build writes ``out``: a second build into
    the same folder (of another spec, or the same) is refused instead of mixing its episodes in."""
    import fcntl

    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with open(out / LOCK, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ConfigError(f"{out}: another build-dataset is writing this folder; wait for it to end or "
                                  "choose another --out") from None
            yield
    finally:
        if created and {p.name for p in out.iterdir()} <= {LOCK}:  # failed before writing anything
            shutil.rmtree(out, ignore_errors=True)


def _nothing_built(out: Path) -> bool:
    """Whether ``out`` holds nothing of a build but its lock, and an ``episodes/`` folder with nothing
    in it but temporaries (what a build of an earlier version killed before its spec.json left)."""
    names = {p.name for p in out.iterdir()}
    if not names <= {LOCK, "episodes"}:
        return False
    eps = out / "episodes"
    return not eps.exists() or (eps.is_dir() and all(p.name.startswith(".") for p in eps.iterdir()))


def _check_foreign(out: Path) -> None:
    """An output is new, or a folder of a build (nothing is written into anything else, not even the lock)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: is a file; a dataset is a folder")
    if out.exists() and not _nothing_built(out) and not (out / "spec.json").is_file():
        raise ConfigError(f"{out}: exists and holds something else than a gapperc dataset; choose a new --out")


def _check_out(out: Path, spec: DatasetSpec) -> None:
    """An output folder is new, or a build of this very spec (to resume or redo)."""
    _check_foreign(out)
    if not out.exists() or _nothing_built(out):
        return
    meta = out / "spec.json"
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


def _roll_out(spec: DatasetSpec, out: Path, worlds: list, backend: Backend, progress) -> dict[int, int]:
    """Every episode of ``spec`` on disk in ``out/episodes``: those already there kept, the others
    run on ``backend`` and written as they arrive. Returns the steps of each, by index."""
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    for i in range(spec.episodes):  # what killed runs left: their temporaries
        sweep_stale(_episode_path(out, i))
    lengths = {}
    for i in range(spec.episodes):
        n = _finished_length(_episode_path(out, i))
        if n is not None:
            lengths[i] = n
            if progress is not None:
                progress(1, n)
    todo = [i for i in range(spec.episodes) if i not in lengths]
    with run_tasks(_episode_task, [(spec.to_dict(), i) for i in todo], backend, init=set_worlds,
                   init_args=(worlds,)) as results:
        for k, (n, data) in results:
            i = todo[k]
            with atomic_output(_episode_path(out, i)) as tmp:  # a damaged file (a disk error, a hand edit) is replaced
                tmp.write_bytes(data)
            lengths[i] = n
            if progress is not None:
                progress(1, n)
    return lengths


def build_dataset(spec: DatasetSpec, out: str | os.PathLike, *, workers: int = 1, backend: Backend | None = None,
                  progress=None) -> BuiltDataset:
    """Build (or finish) the dataset of ``spec`` in ``out``: the episodes not yet on disk run on
    ``backend`` (default: ``workers`` local processes) and are written here as they arrive, so a
    build interrupted on any backend resumes on any other to the same bytes. ``out`` may not lie in
    the spec's world set or hold its noise model, and only one build writes it at a time."""
    backend = backend or Backend("local", workers)
    out = Path(out)
    worlds = _worlds(spec)  # a world set that does not load fails before anything is written
    if "gt+noise" in spec.grid_sources:  # and so does a noise model
        make_noise_model(spec.noise_model)
    check_not_input(out, inputs=[spec.world_set, spec.noise_model], folder=True, what="dataset folder")
    _check_size(spec, out)
    _check_foreign(out)
    with _build_lock(out):
        _check_out(out, spec)  # once no other build can write it
        with connected(backend):  # a cluster that is not there fails before anything is written
            write_json(out / "spec.json", spec.to_dict())  # first: a build killed at any point resumes
            lengths = _roll_out(spec, out, worlds, backend, progress)
        return _consolidate(spec, out, lengths)


def _consolidate(spec: DatasetSpec, out: Path, lengths: dict[int, int]) -> BuiltDataset:
    """``data.zarr`` (every episode, in order, into a fresh store renamed into place) and the manifest."""
    import zarr
    from zarr.codecs import BloscCodec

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
            with np.load(_episode_path(out, i)) as ep:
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
