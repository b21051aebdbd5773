"""--backend ray against a real Ray cluster (``ray start --head``, as the README runs one): the same
bytes as the local process pool, a killed worker's episode re-run, interrupted builds resumed on the
other backend, and clear refusals."""
from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gapperc.dataset import DatasetSpec, build_dataset
from helpers import cli, refused, tree_bytes

pytestmark = pytest.mark.ray

SPEC = DatasetSpec(world_set="smoke", episodes=4, grid_sources=("gt", "lidar"), max_steps=40, seed=11)
TASK_TITLE = b"ray::gapperc._episode_task"
ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def gapperc(*args) -> list[str]:
    return [sys.executable, "-m", "gapperc.cli", *map(str, args)]


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "spec.toml"
    path.write_text("[dataset]\n" + "\n".join(
        f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in SPEC.to_dict().items()))
    return path


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "ds"
    build_dataset(SPEC, out, workers=2)
    return out


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A one-node Ray cluster of 2 CPUs on the loopback address, killed with its process group (a
    graceful ``ray stop`` takes half a minute). A head that exits while starting (it has, once, on a
    fresh machine) is started again on another port, three tries; its log says why."""
    ray = Path(sys.executable).parent / "ray"
    folder = tmp_path_factory.mktemp("ray")
    log = folder / "head.log"
    # Ray >= 2.5x starts a head with token authentication on, and needs the cluster's token first:
    # made here as a user makes it on the head node and copies it to every node (older Rays ignore it)
    token = folder / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    ENV["RAY_AUTH_TOKEN_PATH"] = str(token)
    for _ in range(3):
        port = free_port()
        with log.open("ab") as sink:
            head = subprocess.Popen([str(ray), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
                                     f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                                     "--disable-usage-stats"],
                                    stdout=sink, stderr=sink, env=ENV, start_new_session=True)
        for _ in range(600):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if head.poll() is not None:
                    break
                time.sleep(0.1)
        if head.poll() is None:
            break
        time.sleep(2)
    else:
        pytest.fail("ray start --head exited three times: " + log.read_text()[-2000:])
    try:
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(head.pid, signal.SIGKILL)
        head.wait(60)
        del ENV["RAY_AUTH_TOKEN_PATH"]


def wait_for(predicate, what: str, seconds: float = 300.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        found = predicate()
        if found:
            return found
        time.sleep(0.02)
    pytest.fail(f"timed out waiting for {what}")


def running_episode_tasks() -> list[int]:
    """PIDs of Ray workers running an episode now (Ray titles a busy worker with its task's name)."""
    pids = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and (d / "cmdline").read_bytes().startswith(TASK_TITLE):
                pids.append(int(d.name))
        except OSError:
            pass
    return pids


def test_a_build_on_ray_equals_the_local_build(local, spec_file, cluster, tmp_path):
    out = tmp_path / "ray"
    r = subprocess.run(gapperc("build-dataset", spec_file, "--out", out, "--backend", "ray", "--address", cluster),
                       capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    assert tree_bytes(out) == tree_bytes(local)
    assert len(tree_bytes(local)) > 10


def test_a_killed_ray_worker_has_its_episode_rerun_to_the_same_bytes(local, spec_file, cluster, tmp_path):
    out = tmp_path / "ray"
    p = subprocess.Popen(gapperc("build-dataset", spec_file, "--out", out, "--backend", "ray", "--address", cluster),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
    victim = wait_for(running_episode_tasks, "a Ray worker running an episode")[0]
    os.kill(victim, signal.SIGKILL)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert not Path(f"/proc/{victim}").exists()
    assert tree_bytes(out) == tree_bytes(local)


def _stop_after_first_episode(cmd, out: Path, sig: int) -> None:
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
    wait_for(lambda: (out / "episodes").is_dir() and list((out / "episodes").glob("ep_*.npz")), "a first episode")
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    if sig == signal.SIGTERM:  # the clean-up path: its exit status, one line, no temporaries
        assert p.returncode == 128 + sig and "Traceback" not in err, err
        assert not [f for f in (out / "episodes").iterdir() if f.name.startswith(".")]
    assert not (out / "manifest.json").exists()


def test_interrupted_on_ray_resumed_locally_and_the_other_way(local, spec_file, cluster, tmp_path):
    a = tmp_path / "ray_then_local"
    _stop_after_first_episode(gapperc("build-dataset", spec_file, "--out", a, "--backend", "ray", "--address",
                                      cluster), a, signal.SIGTERM)
    done_on_ray = len(list((a / "episodes").glob("ep_*.npz")))
    assert 1 <= done_on_ray < SPEC.episodes
    build_dataset(SPEC, a, workers=2)
    assert tree_bytes(a) == tree_bytes(local)

    b = tmp_path / "local_then_ray"
    _stop_after_first_episode(gapperc("build-dataset", spec_file, "--out", b, "--workers", 2), b, signal.SIGKILL)
    r = subprocess.run(gapperc("build-dataset", spec_file, "--out", b, "--backend", "ray", "--address", cluster),
                       capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    assert tree_bytes(b) == tree_bytes(local)


SIGNAL_IN_RAY_GET = """
import contextlib, os, signal, sys, threading, time
import ray
from gapperc import parallel

ray.init(address=sys.argv[1], logging_level="WARNING")
signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))  # as gapperc.cli.main
nap = ray.remote(num_cpus=1)(lambda: time.sleep(3) or "awake").remote()
threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
with parallel._signals_held() if sys.argv[2] == "held" else contextlib.nullcontext():
    print(ray.get(nap), flush=True)
print("after the block", flush=True)
"""


@pytest.mark.parametrize("held", ["held", "raw"])
def test_a_sigterm_inside_a_blocking_ray_call_reaches_the_callers_handler(cluster, held):
    """Ray turns a handler's SystemExit raised inside ray.get into exit status 1 (the raw case shows
    it still does, or the held case proves nothing); held, the call finishes and the caller's handler
    runs after it, with its own exit status."""
    r = subprocess.run([sys.executable, "-c", SIGNAL_IN_RAY_GET, cluster, held], capture_output=True, text=True,
                       env=ENV, timeout=120)
    if held == "held":
        assert (r.returncode, r.stdout) == (128 + signal.SIGTERM, "awake\n"), r.stderr
    else:
        assert r.returncode == 1 and "awake" not in r.stdout, (r.returncode, r.stdout, r.stderr)


def test_an_evaluation_on_ray_equals_the_local_one(cluster, untrained, untrained_selector, tmp_path):
    args = ["evaluate", "--worlds", "smoke", "--modes", "auto", "--trials", "2", "--time-limit", "20",
            "--grid-source", "gt", "--gap-policy", untrained, "--selector", untrained_selector]
    # lidar on Ray: test_a_build_on_ray_equals_the_local_build
    r = cli(*args, "--out", tmp_path / "local", "--workers", 2)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(gapperc(*args, "--out", tmp_path / "ray", "--backend", "ray", "--address", cluster),
                       capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    for name in ("trials.csv", "summary.json", "report.html"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


def test_evaluate_policy_on_ray_equals_the_local_one(cluster, untrained):
    args = ["evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "2",
            "--grid-source", "gt"]
    local = cli(*args)
    assert local.returncode == 0, local.stderr
    ray = subprocess.run(gapperc(*args, "--backend", "ray", "--address", cluster), capture_output=True, text=True,
                         env=ENV)
    assert ray.returncode == 0, ray.stderr
    assert json.loads(ray.stdout) == json.loads(local.stdout) and len(json.loads(local.stdout)["episodes"]) == 2


def test_a_local_ray_cluster_is_started_when_no_address_is_given(local, spec_file, tmp_path):
    out = tmp_path / "ray"
    r = subprocess.run(gapperc("build-dataset", spec_file, "--out", out, "--backend", "ray", "--workers", 2),
                       capture_output=True, text=True, env={k: v for k, v in ENV.items() if k != "RAY_ADDRESS"})
    assert r.returncode == 0, r.stderr
    assert tree_bytes(out) == tree_bytes(local)


def test_a_client_with_another_token_is_refused_in_one_line(cluster, untrained_selector, tmp_path):
    """A driver whose token is not the cluster's (a token-authenticated head) gets one line, exit 2."""
    wrong = tmp_path / "auth_token"
    wrong.write_text(secrets.token_hex(32))
    args = ["evaluate-policy", untrained_selector, "--worlds", "smoke", "--episodes", "1"]
    r = subprocess.run(gapperc(*args, "--backend", "ray", "--address", cluster), capture_output=True, text=True,
                       env={**ENV, "RAY_AUTH_TOKEN_PATH": str(wrong)}, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cannot start or reach the Ray cluster" in r.stderr, r.stderr


@pytest.mark.parametrize("case", ["no ray", "nobody at the address", "address without ray"])
def test_refusals_are_one_line_and_write_nothing(spec_file, tmp_path, case):
    out = tmp_path / "ds"
    args = ["build-dataset", spec_file, "--out", out]
    if case == "no ray":  # the plain install: importing ray fails
        cmd = [sys.executable, "-c", "import sys; sys.modules['ray'] = None; from gapperc.cli import main; "
               f"sys.exit(main({[str(a) for a in args] + ['--backend', 'ray']!r}))"]
        expect = "pip install 'gapperc[ray]'"
    elif case == "nobody at the address":
        cmd, expect = gapperc(*args, "--backend", "ray", "--address", f"127.0.0.1:{free_port()}"), "no Ray cluster"
    else:
        cmd, expect = gapperc(*args, "--address", "127.0.0.1:6379"), "needs --backend ray"
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 2, r.stderr
    assert expect in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()


def test_training_on_ray_actors_gives_the_local_workers_weights(cluster, tmp_path):
    """`train gap-policy --backend ray`: the rollout workers are Ray actors with the same member split
    as 2 local worker processes, and the trained weights are the same, tensor for tensor."""
    import torch

    tiny = 'n_steps = 20\nminibatch = 40\nepochs = 1\neval_every = 0\neval_episodes = 1\n' \
           'eval_worlds = "smoke"\ntest_worlds = "smoke"\nthreads = 1\n'
    (tmp_path / "workers.toml").write_text(tiny + 'inference = "workers"\n')
    (tmp_path / "learner.toml").write_text(tiny + 'inference = "learner"\n')
    args = ["train", "gap-policy", "--config", tmp_path / "workers.toml", "--worlds", "smoke", "--steps", "160",
            "--envs", "4", "--workers", "2", "--test-episodes", "1"]
    r = cli(*args, "--out", tmp_path / "local")
    assert r.returncode == 0, r.stderr
    r = subprocess.run(gapperc(*args, "--out", tmp_path / "ray", "--backend", "ray", "--address", cluster),
                       capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    local, ray = (torch.load(tmp_path / f"{n}.pt", weights_only=True) for n in ("local", "ray"))
    assert local["info"]["steps"] == ray["info"]["steps"] == 160
    for name, tensor in local["state_dict"].items():
        assert torch.equal(tensor, ray["state_dict"][name]), name
    args[3] = tmp_path / "learner.toml"  # the policy in the learner: no actors to hold it
    refused(cli(*args, "--out", tmp_path / "learner", "--backend", "ray", "--address", cluster),
            'inference = "workers"')
    assert not (tmp_path / "learner.pt").exists()
