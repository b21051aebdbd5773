"""Reading ``.pt`` files safely: weights only, never code.

A ``.pt`` file is a pickle, and a pickle can call any function while it is read. Every checkpoint
gapperc opens (policies, the supervised selector and regressor, a run's resumable ``state.pt``) goes
through :func:`read_checkpoint`, which lets torch rebuild only tensors and plain containers
(``weights_only=True``): a file that asks for anything else is refused before any of it runs.
Weights are then put into their network by :func:`load_weights`, which refuses weights that do not
fit the network or are not finite.
"""
from __future__ import annotations

import pickle
from pathlib import Path

import torch

from gapperc.errors import ConfigError


def read_checkpoint(path: str | Path, what: str = "checkpoint", role: str | None = None):
    """The plain object (dicts, lists, numbers, strings, tensors) a ``.pt`` file holds, or one
    ConfigError line: missing, not a regular file, unreadable, or holding anything but weights.
    ``path`` may be a registry name (:func:`gapperc.learn.registry.resolve`, for ``role``)."""
    from gapperc.files import note_input
    from gapperc.learn.registry import resolve

    path = Path(resolve(path, role))
    note_input(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such {what}")
    if not path.is_file():
        raise ConfigError(f"{path}: not a regular file; a {what} is a .pt file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "weights_only" in str(err) or "Weights only" in str(err):
            raise ConfigError(f"{path}: refused: it holds objects other than weights, which could run code when "
                              f"opened; gapperc reads weights only (is it a gapperc {what}?)") from None
        raise ConfigError(f"{path}: not a readable {what} (UnpicklingError)") from err
    except Exception as err:  # noqa: BLE001  torch raises many types for a damaged file
        raise ConfigError(f"{path}: not a readable {what} ({type(err).__name__})") from err


def load_weights(net: torch.nn.Module, state_dict, path: str | Path) -> torch.nn.Module:
    """``net`` with ``state_dict`` loaded, or one ConfigError line: weights of another shape or set of
    layers than the checkpoint's own config describes, or any weight NaN or infinite (a diverged run:
    it would score as if it chose at random, or raise from torch)."""
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise ConfigError(f"{path}: its weights are not a state dict of tensors")
    bad = [k for k, v in state_dict.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ConfigError(f"{path}: {len(bad)} weight tensor(s) hold NaN or infinite values ({bad[0]}, ...); "
                          "the run that wrote it diverged")
    try:
        net.load_state_dict(state_dict)
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        first = str(err).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0] if first else type(err).__name__
        raise ConfigError(f"{path}: its weights do not fit the network its config describes ({detail})") from None
    return net


def build_net(cls: type[torch.nn.Module], config, path: str | Path) -> torch.nn.Module:
    """``cls(**config)``, or one ConfigError line when the checkpoint's network config does not build."""
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: its network config is missing")
    try:
        return cls(**config)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ConfigError(f"{path}: its network config does not build a {cls.__name__} ({err})") from None
