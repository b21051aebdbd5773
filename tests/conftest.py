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


def pytest_collection_modifyitems(items):
    """Every test that reads the real recording is marked ``real_data``."""
    for item in items:
        if "real_packets_bag" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.real_data)
