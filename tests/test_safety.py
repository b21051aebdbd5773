"""Nothing lost, nothing silently wrong: outputs never replace what the user owns or escape --out,
user errors are one line and exit 2 before anything is written, killed runs leave no workers and no
temporaries behind."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gapperc.files import MARK, atomic_output, sweep_stale
from helpers import cli, digest, refused

SMOKE_SPEC = Path(__file__).resolve().parents[1] / "datasets" / "smoke.toml"


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("w") / "worlds"
    r = cli("make-world", "--set", "smoke", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def clouds(world_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("c") / "c.npz"
    r = cli("raycast-world", world_dir / "smoke_000.json", "--duration", "0.3", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def test_folder_outputs_never_replace_what_the_user_owns(world_dir, tmp_path):
    world = world_dir / "smoke_000.json"
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("mine")
    a_file = tmp_path / "a_file"
    a_file.write_text("mine too")
    before = {**digest(notes), **digest(a_file)}
    for fmt in ("pcd", "ply", "npz-per-rev"):
        refused(cli("raycast-world", world, "--duration", "0.2", "--format", fmt, "--out", notes), "exists")
        refused(cli("raycast-world", world, "--duration", "0.2", "--format", fmt, "--out", notes, "--overwrite"),
                "did not write")
        refused(cli("raycast-world", world, "--duration", "0.2", "--format", fmt, "--out", a_file, "--overwrite"),
                "is a file")
    # `--out .` in a folder that holds the input world: the input is inside the output
    refused(cli("raycast-world", "smoke_000.json", "--duration", "0.2", "--format", "pcd", "--out", ".", "--overwrite",
                cwd=world_dir), "input")
    assert {**digest(notes), **digest(a_file)} == before
    # a folder gapperc wrote is replaced with --overwrite, and only then
    pcd = tmp_path / "pcd"
    assert cli("raycast-world", world, "--duration", "0.2", "--format", "pcd", "--out", pcd).returncode == 0
    assert (pcd / MARK).is_file() and len(list(pcd.glob("scan_*.pcd"))) == 2
    refused(cli("raycast-world", world, "--duration", "0.2", "--format", "pcd", "--out", pcd), "--overwrite")
    r = cli("raycast-world", world, "--duration", "0.3", "--format", "pcd", "--out", pcd, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert len(list(pcd.glob("scan_*.pcd"))) == 3
    # the demo into a folder that holds the user's worlds
    mine = tmp_path / "demo"
    (mine / "worlds").mkdir(parents=True)
    (mine / "worlds" / "lab.obj").write_text("o lab\n")
    refused(cli("demo", "--out", mine, "--overwrite"), "did not write")
    assert (mine / "worlds" / "lab.obj").read_text() == "o lab\n"


def test_an_output_that_is_an_input_is_always_refused(clouds, world_dir, tmp_path):
    before = digest(clouds)
    mesh = world_dir / "smoke_000.ply"  # the mesh the sidecar names is an input too
    kept = digest(mesh)
    refused(cli("raycast-world", world_dir / "smoke_000.json", "--duration", "0.2", "--out", mesh, "--overwrite"),
            "input")
    assert digest(mesh) == kept
    refused(cli("fuse", clouds, "--out", clouds), "input")
    refused(cli("fuse", clouds, "--out", clouds, "--overwrite"), "input")
    # the preview beside the grids would land on the input, or on the grids themselves
    as_png = tmp_path / "clouds.png"
    as_png.write_bytes(clouds.read_bytes())
    refused(cli("fuse", as_png, "--out", tmp_path / "clouds.npz", "--overwrite"), "input")
    refused(cli("fuse", clouds, "--out", tmp_path / "g.mp4"), "same file")
    assert digest(clouds) == before and as_png.read_bytes() == clouds.read_bytes()
    bag = tmp_path / "bag"
    assert cli("raycast-world", world_dir / "smoke_000.json", "--duration", "0.3", "--format", "bag", "--out",
               bag).returncode == 0
    before = digest(bag)
    mcap = next(bag.glob("*.mcap"))
    refused(cli("bag-to-grid", bag, "--out", mcap, "--overwrite"), "input")
    refused(cli("bag-to-grid", bag, "--out", bag / "grids.npz"), "input")
    refused(cli("bag-to-grid", bag, "--out", tmp_path / "g.npz", "--bag-out", bag), "input")
    assert digest(bag) == before
    # existing grids are kept unless --overwrite
    g = tmp_path / "g.npz"
    assert cli("fuse", clouds, "--out", g, "--no-preview").returncode == 0
    kept = digest(g)
    refused(cli("fuse", clouds, "--out", g, "--no-preview"), "--overwrite")
    assert digest(g) == kept
    assert cli("fuse", clouds, "--out", g, "--no-preview", "--overwrite").returncode == 0


def test_names_read_from_files_never_escape_out(world_dir, tmp_path):
    evil = tmp_path / "evil_set"
    evil.mkdir()
    for f in ("smoke_000.json", "smoke_000.ply"):
        (evil / f).write_bytes((world_dir / f).read_bytes())
    side = json.loads((evil / "smoke_000.json").read_text())
    side["name"] = "../../evil"
    (evil / "smoke_000.json").write_text(json.dumps(side))
    (evil / "set.json").write_text(json.dumps({"worlds": ["smoke_000"]}))
    refused(cli("render-grid", evil, "--out", tmp_path / "out" / "deep"), "plain file name")
    assert not list(tmp_path.rglob("evil*.png"))
    side["name"] = ".hidden"
    (evil / "smoke_000.json").write_text(json.dumps(side))
    refused(cli("render-grid", evil, "--out", tmp_path / "out"), "plain file name")
    assert not (tmp_path / "out").exists()


def test_user_errors_are_one_line_before_anything_is_written(world_dir, clouds, tmp_path):
    world = world_dir / "smoke_000.json"
    out = tmp_path / "o"
    (tmp_path / "w").mkdir()
    cases = [
        (("make-world", "--out", out, "--seed", "-1"), "--seed"),
        (("make-world", "--out", out, "--width-min", "nan"), "finite"),
        (("make-world", "--out", out, "--clutter-max", "-1"), "--clutter-max"),
        (("record", world, "--out", out, "--seconds", "nan"), "finite"),
        (("record", world, "--out", out, "--seconds", "-1"), "> 0"),
        (("record", world, "--out", out, "--distro", "foo"), "--distro"),
        (("render-grid", world, "--out", out, "--x", "nan"), "finite"),
        (("render-grid", world, "--out", tmp_path / "g.foo"), "PNG"),
        (("raycast-world", world, "--out", out, "--format", "foo"), "--format"),
        (("raycast-world", world, "--out", out, "--storage", "foo", "--format", "bag"), "--storage"),
        (("bag-to-grid", clouds, "--out", out, "--pose-source", "foo"), "--pose-source"),
        (("raycast-world", world, "--out", out, "--gimbal-rev-s", "nan"), "finite"),
        (("raycast-world", world, "--out", out, "--mount-height", "nan"), "finite"),
        (("raycast-world", world, "--out", out, "--mount-height", "1e9"), "mount_xyz"),
        (("raycast-world", world, "--out", out, "--duration", "1e9"), "GB"),
        (("raycast-world", world, "--out", "/proc/gapperc.npz", "--duration", "0.1"), "gapperc.npz"),
        (("build-dataset", SMOKE_SPEC, "--out", out, "--workers", "0"), "--workers"),
        (("build-dataset", SMOKE_SPEC, "--out", clouds), "is a file"),
        (("train", "aux", "--data", tmp_path / "w", "--test-data", tmp_path / "w", "--out", out), "data.zarr"),
        (("bag-to-grid", clouds, "--out", out), "not a bag"),
    ]
    for args, needle in cases:
        refused(cli(*args), needle)
        assert not out.exists(), args
    # spec errors, refused before the output folder exists
    for text, needle in (('noise = "foo"', "noise"), ("episodes = 2.5", "episodes"),
                         ('grid_sources = "lidar"', "grid_sources"), ("seed = -3", "seed")):
        spec = tmp_path / "s.toml"
        spec.write_text(f"[dataset]\n{text}\n")
        refused(cli("build-dataset", spec, "--out", out), needle)
        assert not out.exists()
    # sidecar type errors and NaN vertices are named as such
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "w.json").write_text(json.dumps({"mesh": 5,
                                            "gap": {"centre": [0, 0, 0], "normal": [1, 0, 0], "width": 0.8}}))
    refused(cli("render-grid", bad / "w.json", "--out", tmp_path / "g.png"), "'mesh'")
    ply = (world_dir / "smoke_000.ply").read_bytes()
    side = json.loads(world.read_text())
    for k in ("mesh_sha256", "faces"):
        side.pop(k)
    import trimesh

    mesh = trimesh.load(world_dir / "smoke_000.ply", process=False)
    mesh.vertices[3] = np.nan
    mesh.export(bad / "nan.ply")
    (bad / "nan.json").write_text(json.dumps({**side, "mesh": "nan.ply", "name": "nan"}))
    refused(cli("render-grid", bad / "nan.json", "--out", tmp_path / "g.png"), "non-finite vertex")
    assert ply == (world_dir / "smoke_000.ply").read_bytes()


def test_documented_trajectory_csv_header_is_read(world_dir, tmp_path):
    csv = tmp_path / "poses.csv"
    csv.write_text("t,x,y,yaw\n0,-3,0,0\n1,-2.5,0,0\n")
    out = tmp_path / "c.npz"
    r = cli("raycast-world", world_dir / "smoke_000.json", "--trajectory", csv, "--out", out, "--noise", "none")
    assert r.returncode == 0, r.stderr
    with np.load(out) as f:
        np.testing.assert_allclose(f["trajectory_poses"][:, 0], [-3, -2.5])
    csv.write_text("time,east,north\n0,1,2\n")
    refused(cli("raycast-world", world_dir / "smoke_000.json", "--trajectory", csv, "--out", tmp_path / "d.npz"),
            "header")


def test_kernels_never_see_values_they_cannot_index(clouds, tmp_path):
    """A believed trajectory 1e300 m away (it used to crash the fusion kernel) is refused."""
    with np.load(clouds) as f:
        d = dict(f)
    d["believed_poses"] = d["believed_poses"].copy()
    d["believed_poses"][:, 0] = 1e300
    huge = tmp_path / "huge.npz"
    np.savez(huge, **d)
    refused(cli("fuse", huge, "--out", tmp_path / "g.npz"), "bounds")


def test_temporaries_of_killed_runs_are_swept(tmp_path):
    target = tmp_path / "c.npz"
    dead = tmp_path / ".c.npz.gapperc-tmp-999999999-deadbeef.npz"
    live = tmp_path / f".c.npz.gapperc-tmp-{os.getpid()}-0123abcd.npz"
    legacy = tmp_path / ".c.npz.tmp.npz"
    other = tmp_path / ".d.npz.gapperc-tmp-999999999-deadbeef.npz"
    for p in (dead, live, legacy, other):
        p.write_bytes(b"x" * 10)
    with atomic_output(target) as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole"
    assert not dead.exists() and not legacy.exists()
    assert live.exists() and other.exists()  # a running writer's, and another target's
    assert sweep_stale(tmp_path / "d.npz") == [other]
    # an error inside the block leaves neither the target nor a temporary
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "e.npz") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["c.npz", live.name])


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
@pytest.mark.slow
def test_killed_build_leaves_no_workers(sig, tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[dataset]\nworld_set = "smoke"\nepisodes = 4\ngrid_sources = ["gt", "lidar"]\nmax_steps = 150\n')
    out = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-m", "gapperc.cli", "build-dataset", str(spec), "--out", str(out),
                          "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers = []
    for _ in range(1200):  # until both workers run
        workers = _children(p.pid)
        if len(workers) >= 2:
            break
        time.sleep(0.05)
    assert len(workers) >= 2, "the build never started its workers"
    time.sleep(0.5)
    p.send_signal(sig)
    p.wait()
    for _ in range(200):  # the kernel delivers the workers' death signal right away
        if not any(_alive(w) for w in workers):
            break
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers), "workers outlived their build"
    if sig == signal.SIGTERM:
        assert "Traceback" not in p.stderr.read().decode()
        assert not list((out / "episodes").glob(".*")), "a temporary was left behind"
    assert not (out / "manifest.json").exists()


def test_leaving_a_pool_stops_workers_that_would_not_stop_themselves():
    """Leaving a local pool (an error, Ctrl-C, SIGTERM) ends its workers there and then, even
    workers whose own exit would wait (here on a thread of theirs that runs ten more minutes, as an
    open3d or executor thread can): ``multiprocessing.Pool`` sends them SIGTERM, which in a worker
    forked from the CLI raises SystemExit, and then joins them for ever. The child gets two minutes."""
    code = ("import signal, threading, time\n"
            "from gapperc.parallel import Backend, run_tasks\n"
            "def task(s):\n"
            "    threading.Thread(target=time.sleep, args=(s,)).start()\n"
            "    time.sleep(s)\n"
            "def term(signum, frame):\n"
            "    raise SystemExit(128 + signum)\n"
            "def alarm(signum, frame):\n"
            "    raise TimeoutError\n"
            "signal.signal(signal.SIGTERM, term)\n"
            "signal.signal(signal.SIGALRM, alarm)\n"
            "signal.alarm(2)\n"
            "try:\n"
            "    with run_tasks(task, [600.0, 600.0], Backend(workers=2)) as results:\n"
            "        list(results)\n"
            "except TimeoutError:\n"
            "    print('left')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.split() == ["left"], r.stderr


def test_main_gives_back_the_callers_sigterm_handler():
    from gapperc.cli import main

    before = signal.getsignal(signal.SIGTERM)
    assert main(["--help"]) == 0
    assert signal.getsignal(signal.SIGTERM) is before


def test_damaged_episode_is_rolled_out_again(tmp_path):
    from gapperc.dataset import DatasetSpec, build_dataset

    spec = DatasetSpec(world_set="smoke", episodes=2, grid_sources=("gt",), max_steps=20, seed=3)
    build_dataset(spec, tmp_path / "a")
    ep = tmp_path / "a" / "episodes" / "ep_00001.npz"
    whole = ep.read_bytes()
    ep.write_bytes(whole[: len(whole) // 2])
    m = build_dataset(spec, tmp_path / "a")
    assert ep.read_bytes() == whole and m.episodes == 2


def test_json_outputs_parse_strictly(clouds, world_dir, tiny_dataset, tmp_path):
    """metrics.json (NaN where a class is absent from a band) and the dataset's JSON parse under a
    strict parser, as a browser's JSON.parse would: no NaN or Infinity tokens."""
    def strict(text):
        def refuse(token):
            raise ValueError(f"non-JSON token {token}")

        return json.loads(text, parse_constant=refuse)

    r = cli("fuse", clouds, "--world", world_dir / "smoke_000.json", "--out", tmp_path / "g.npz", "--no-preview")
    assert r.returncode == 0, r.stderr
    metrics = strict((tmp_path / "g.metrics.json").read_text())
    values = json.dumps(metrics)
    assert "null" in values  # the absent classes, written as null
    for name in ("manifest.json", "spec.json"):
        strict((tiny_dataset / name).read_text())
