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
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from gapperc.dataset.episode import FIELDS, episode_seed, rollout
from gapperc.dataset.spec import DatasetSpec
from gapperc.errors import ConfigError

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
        return index, int(np.load(path)["step"].shape[0])
    ep = rollout(spec, index, _worlds(spec))
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, **ep)
    os.replace(tmp, path)
    return index, len(ep["step"])


def _check_out(out: Path, spec: DatasetSpec) -> None:
    """An output folder is new, or a build of this very spec (to resume or redo)."""
    if not out.exists() or not any(out.iterdir()):
        return
    meta = out / "spec.json"
    if not meta.is_file():
        raise ConfigError(f"{out}: exists and holds something else than a gapperc dataset; choose a new --out")
    if json.loads(meta.read_text()) != json.loads(json.dumps(spec.to_dict())):
        raise ConfigError(f"{out}: holds a dataset of another spec; choose a new --out (nothing was overwritten)")


def build_dataset(spec: DatasetSpec, out: str | os.PathLike, *, workers: int = 1, progress=None) -> dict:
    """Build (or finish) the dataset of ``spec`` in ``out``. Returns the manifest."""
    import zarr
    from zarr.codecs import BloscCodec

    out = Path(out)
    _check_out(out, spec)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    (out / "spec.json").write_text(json.dumps(spec.to_dict(), indent=1))
    jobs = [(spec.to_dict(), i, str(out)) for i in range(spec.episodes)]
    lengths = {}
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            for i, n in pool.map(_episode_job, jobs, chunksize=1):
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
    tmp = out / ".data.zarr.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    root = zarr.open_group(tmp, mode="w", zarr_format=3)
    total = sum(lengths.values())
    arrays = {k: root.create_array(k, shape=(total, *shape), dtype=dtype, chunks=(CHUNK, *shape),
                                   compressors=BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle"))
              for k, (shape, dtype) in FIELDS.items()}
    digests = {k: hashlib.sha256() for k in FIELDS}
    start = 0
    for i in range(spec.episodes):
        with np.load(out / "episodes" / f"ep_{i:05d}.npz") as ep:
            n = ep["step"].shape[0]
            for k in FIELDS:
                arrays[k][start:start + n] = ep[k]
                digests[k].update(np.ascontiguousarray(ep[k]).tobytes())
        start += n
    final = out / "data.zarr"
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    manifest = {
        "format": FORMAT, "spec": spec.to_dict(), "versions": _versions(), "episodes": spec.episodes,
        "samples": total, "episode_lengths": [lengths[i] for i in range(spec.episodes)],
        "episode_seeds": [episode_seed(spec, i) for i in range(spec.episodes)],
        "split": {"world_set": spec.world_set, "worlds": sorted({int(v) for v in np.asarray(zarr.open_array(final / 'world'))})},
        "fields": {k: {"shape": list(s), "dtype": np.dtype(d).name} for k, (s, d) in FIELDS.items()},
        "sha256": {k: d.hexdigest() for k, d in digests.items()},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def _versions() -> dict:
    import gapperc

    return {"gapperc": gapperc.__version__, "numpy": np.__version__}
