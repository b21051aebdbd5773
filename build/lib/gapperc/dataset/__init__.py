"""Datasets: specs, build-dataset (parallel, resumable, zarr), and a torch Dataset."""
from gapperc.dataset.build import build_dataset
from gapperc.dataset.spec import DatasetSpec, load_spec

__all__ = ["DatasetSpec", "build_dataset", "load_spec"]
