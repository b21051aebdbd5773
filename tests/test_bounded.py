"""Recordings a user cannot shape: bag-to-grid holds a large floor in bounded memory, refuses what
cannot fit before it starts, and SIGTERM ends it (or any command) before its work is done, even
inside a long compiled call, with no temporaries left. (The 30 s waits guard against a hang; no
test here times anything: the machine's load is not the code's.)"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import cli, peak_rss_mb, refused, room_bag

pytestmark = pytest.mark.slow
GAPPERC = [sys.executable, "-m", "gapperc.cli"]


@pytest.fixture(scope="module")
def large_floor(tmp_path_factory) -> Path:
    """Eight revolutions of a static scan whose floor holds 300,000 points, 0.85 m below the sensor,
    in a room with walls 3 m away."""
    return room_bag(tmp_path_factory.mktemp("floor") / "floor", 300_000, 8)


def test_a_large_floor_converts_in_bounded_memory(large_floor, tmp_path):
    """The floor is found where it is and the walls are where they are, and the process stays
    under 1.5 GB (the full-matrix SVD of its floor inliers asked for 700 GB)."""
    out = tmp_path / "g.npz"
    rc, peak, err = peak_rss_mb(["-m", "gapperc.cli", "bag-to-grid", str(large_floor), "--pose-source", "none",
                                 "--out", str(out)])
    assert rc == 0, err
    assert peak < 1500, peak
    assert "base_link put on the floor fitted 0.85 m below the sensor" in err
    states = np.load(out)["states"]
    assert len(states) == 8
    g = states[-1]
    # cells of 0.1 m about the robot at (40, 40): walls at 3 m lie at index 40 +- 30
    occ = np.argwhere(g == 1)
    ring = np.maximum(np.abs(occ[:, 0] + 0.5 - 40), np.abs(occ[:, 1] + 0.5 - 40))
    assert len(occ) > 100 and np.all(np.abs(ring - 30) <= 1.5), np.unique(ring)


def test_a_cloud_too_large_for_the_machine_is_refused_before_any_work(large_floor, tmp_path, monkeypatch):
    """The machine's free memory, as the OS would report it on a small machine: one line with the
    estimate, nothing written."""
    import gapperc.bags.to_grid as to_grid

    monkeypatch.setattr(to_grid, "available_memory", lambda: 200 << 20)
    r = cli("bag-to-grid", large_floor, "--pose-source", "none", "--out", tmp_path / "g.npz")
    refused(r, "needs about")
    assert "GB to convert, and this machine has 0.2 GB free" in r.stderr
    assert not list(tmp_path.iterdir())


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if ".gapperc-tmp-" in p.name]


def test_sigterm_ends_bag_to_grid_before_it_is_done(large_floor, tmp_path):
    """SIGTERM once the conversion writes (its temporary grid file exists): exit 143, killed by the
    signal rather than finished, no grids and no temporaries."""
    out = tmp_path / "g.npz"
    p = subprocess.Popen([*GAPPERC, "bag-to-grid", str(large_floor), "--pose-source", "none", "--out", str(out),
                          "--clouds-out", str(tmp_path / "clouds")], stderr=subprocess.PIPE, text=True)
    while not _temporaries(tmp_path) and p.poll() is None:
        time.sleep(0.01)
    assert p.poll() is None, "the conversion ended before it could be signalled"
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=30)
    assert p.returncode == 128 + signal.SIGTERM, p.stderr.read()
    assert not out.exists() and not _temporaries(tmp_path) and not (tmp_path / "clouds").exists()


LONG_CALL = """
import signal, sys, numpy as np
from numba import njit
from gapperc.files import atomic_output
from gapperc.signals import ending_promptly

@njit(nogil=True, cache=False)
def spin(n):
    s = 0.0
    for i in range(n):
        s += np.sin(i)
    return s

spin(10)
signal.signal(signal.SIGINT, signal.default_int_handler)  # a foreground process (a background job ignores Ctrl-C)
with ending_promptly(), atomic_output(sys.argv[1]) as tmp:
    open(tmp, "w").write("partial")
    print("in the call", flush=True)
    spin(10 ** 11)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_ends_a_long_compiled_call(tmp_path, sig):
    """The main thread is inside a numba kernel that would run for minutes: the watchdog removes the
    temporary output and ends the process (exit 128 + the signal, not the kernel's end)."""
    p = subprocess.Popen([sys.executable, "-c", LONG_CALL, str(tmp_path / "out.txt")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "in the call\n", p.stderr.read()
    time.sleep(0.5)  # into the kernel (minutes long): a signal before it would be handled by Python itself
    p.send_signal(sig)
    p.wait(timeout=30)
    assert p.returncode == 128 + sig, (p.returncode, p.stderr.read())
    assert list(tmp_path.iterdir()) == []
