from __future__ import annotations

import os
from pathlib import Path

import pytest

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def smoke_worlds():
    from gapperc.world import make_world_set

    return make_world_set("smoke")


@pytest.fixture(scope="session")
def real_packets_bag() -> Path:
    """The real VLP-16 recording in ../shared; skipped where absent, except under CI."""
    path = REAL_DATA / "vlp16_packets"
    if not path.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{path} is missing under CI")
        pytest.skip(f"real recording not found at {path}")
    return path


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """The dataset of :func:`helpers.tiny_spec`, built once a session (read it, never write into it)."""
    from gapperc.dataset import build_dataset
    from helpers import tiny_spec

    out = tmp_path_factory.mktemp("tiny_dataset") / "smoke"
    build_dataset(tiny_spec(), out, workers=1)
    return out


@pytest.fixture(scope="session")
def untrained(tmp_path_factory) -> Path:
    """A gap policy of fresh seeded weights, saved as training saves one: the model of the tests of
    mechanics (replays, backends, reports, refusals), so that changing the registry cannot break them.
    Its episodes end quickly and deterministically."""
    from dataclasses import asdict

    from gapperc.learn.online import OnlineConfig, make_net
    from gapperc.learn.policies import save_policy

    cfg = OnlineConfig(task="gap", worlds="smoke", grid_source="lidar", seed=1)
    return save_policy(make_net(cfg), tmp_path_factory.mktemp("untrained") / "gap.pt", train=asdict(cfg), info={})


@pytest.fixture(scope="session")
def untrained_selector(untrained, tmp_path_factory) -> Path:
    """An RL selector of fresh seeded weights over :func:`untrained`."""
    from dataclasses import asdict

    from gapperc.learn.online import OnlineConfig, make_net
    from gapperc.learn.policies import save_policy

    cfg = OnlineConfig(task="selector", worlds="smoke", grid_source="gt", gap_policy=str(untrained), seed=2)
    return save_policy(make_net(cfg), untrained.with_name("selector.pt"), train=asdict(cfg), info={})


def pytest_collection_modifyitems(items):
    """Every test that reads the real recording is marked ``real_data``."""
    for item in items:
        if "real_packets_bag" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.real_data)
