"""A real Ray cluster, as docs/sweeps.md sets one up: token authentication (Ray 2.61 turns it on for every
cluster), a head and a second node started with ``ray start`` on loopback, one CPU each, and ``sb3-vpcpm sweep
--address`` joining it. One train job's worker is killed by its pid: Ray retries the job, the run resumes from its
checkpoint, every job ends done, and a second start skips them all."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from sb3_vpcpm.callbacks import read_eval_csv
from sb3_vpcpm.sweep import check_spec, pid_file, plan

RAY = str(Path(sys.executable).with_name("ray"))
SB3_VPCPM = str(Path(sys.executable).with_name("sb3-vpcpm"))
TRAIN_ARGS = {"env_steps": 1600, "eval_freq": 400, "eval_episodes": 1, "render_profile": "fast",
              "checkpoint_every": 160, "keep_buffer": False,
              "algo_overrides": {"batch_size": 8, "buffer_size": 500, "learning_starts": 10, "image_size": 48,
                                 "crop_size": 40},
              "policy_overrides": {"net_arch": [16], "features_extractor_kwargs": {"n_filters": 4, "n_layers": 2}}}
SPEC = {"name": "cluster", "tasks": ["cartpole-swingup"],
        "train": {"resources": {"num_cpus": 1}, "grid": {"encoder": ["scratch"], "seed": [0, 1]}, "args": TRAIN_ARGS}}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _stop(process: subprocess.Popen) -> None:
    """Stop a ``ray start --block`` and everything it started (its own session), never another Ray of this
    machine (``ray stop`` would stop every one)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        pass
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=15)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The address of a two-node cluster with token authentication, and the environment that reaches it."""
    home = tmp_path_factory.mktemp("home")  # the token goes to HOME/.ray/auth_token: never the user's own
    # Ray's session folder holds AF_UNIX sockets, whose paths may not exceed 107 bytes: a short folder of /tmp
    sessions = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    env = {**os.environ, "HOME": str(home), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "RAY_USAGE_STATS_ENABLED": "0"}
    for name in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE"):
        env.pop(name, None)
    tokenless = subprocess.Popen([RAY, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port",
                                  str(_free_port()), "--num-cpus", "1", "--temp-dir", str(sessions),
                                  "--include-dashboard", "false"],
                                 env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 start_new_session=True)
    try:
        output, _ = tokenless.communicate(timeout=120)
    except subprocess.TimeoutExpired:  # it started a cluster: stop it, and fail
        _stop(tokenless)
        output = ""
    assert tokenless.returncode not in (0, None, -signal.SIGTERM, -signal.SIGKILL) and "get-auth-token" in output, \
        "ray start --head without a token was expected to refuse (Ray 2.61's token authentication)"
    generated = subprocess.run([RAY, "get-auth-token", "--generate"], env=env, capture_output=True, text=True,
                               timeout=60, check=True)
    token = (home / ".ray" / "auth_token").read_text().strip()
    assert token and token in generated.stdout
    env = {**env, "RAY_AUTH_TOKEN": token}  # what every node and client needs, here by environment
    port = _free_port()
    address = f"127.0.0.1:{port}"
    logs = home / "logs"
    logs.mkdir()
    started = []
    try:
        started.append(subprocess.Popen(
            [RAY, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
             "--num-cpus", "1", "--temp-dir", str(sessions), "--include-dashboard", "false"],
            env=env, stdout=open(logs / "head.log", "w"), stderr=subprocess.STDOUT, start_new_session=True))
        _wait_for_nodes(address, env, 1, started)
        started.append(subprocess.Popen(
            [RAY, "start", "--block", "--address", address, "--node-ip-address", "127.0.0.1", "--num-cpus", "1"],
            env=env, stdout=open(logs / "worker.log", "w"), stderr=subprocess.STDOUT, start_new_session=True))
        _wait_for_nodes(address, env, 2, started)
        yield address, env
    finally:
        for process in reversed(started):
            _stop(process)
        shutil.rmtree(sessions, ignore_errors=True)


COUNT_NODES = """
import sys, ray
ray.init(address=sys.argv[1], log_to_driver=False)
print(sum(node["Alive"] for node in ray.nodes()))
"""


def _wait_for_nodes(address: str, env: dict, count: int, started: list, timeout: float = 600) -> None:
    """Until ``count`` nodes are alive (a loaded machine takes minutes to start a node: be patient)."""
    deadline, last = time.monotonic() + timeout, ""
    while True:
        assert all(p.poll() is None for p in started), "a ray start --block ended: see its log under HOME/logs"
        try:
            found = subprocess.run([sys.executable, "-c", COUNT_NODES, address], env=env, capture_output=True,
                                   text=True, timeout=180)
            if found.returncode == 0 and found.stdout.strip().splitlines()[-1:] == [str(count)]:
                return
            last = found.stderr[-500:]
        except subprocess.TimeoutExpired:
            last = "a client did not connect within 180 s"
        assert time.monotonic() < deadline, f"{count} nodes never joined: {last}"
        time.sleep(2)


def test_a_client_without_the_token_is_refused(cluster, tmp_path):
    address, env = cluster
    # no RAY_AUTH_TOKEN, and a HOME without .ray/auth_token
    bare = {**{k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN"}, "HOME": str(tmp_path)}
    found = subprocess.run([sys.executable, "-c", COUNT_NODES, address], env=bare, capture_output=True, text=True,
                           timeout=300)
    assert found.returncode != 0 and "token" in found.stderr.lower()


def test_a_sweep_on_the_cluster_survives_a_killed_worker_and_starts_again_skipping_all(cluster, tmp_path):
    address, env = cluster
    spec_path = tmp_path / "cluster.json.yaml"
    spec_path.write_text(json.dumps(SPEC))  # JSON is YAML
    root = tmp_path / "root"
    jobs = plan(check_spec(json.loads(json.dumps(SPEC))))
    command = [SB3_VPCPM, "sweep", str(spec_path), "--address", address, "--root", str(root), "--no-report"]
    sweep = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim, deadline = jobs[0], time.monotonic() + 300
    out = root / victim.run_id
    while not ((out / "checkpoint" / "config.json").is_file() and pid_file(root, victim).is_file()):
        assert sweep.poll() is None, sweep.communicate()
        assert time.monotonic() < deadline, "the run never checkpointed"
        time.sleep(0.2)
    os.kill(int(pid_file(root, victim).read_text()), signal.SIGKILL)
    stdout, stderr = sweep.communicate(timeout=600)
    assert sweep.returncode == 0, stderr[-2000:]
    assert f"{len(jobs)} of {len(jobs)} jobs done or already done, 0 failed" in stdout, stdout
    meta = json.loads((out / "run.json").read_text())
    assert len(meta["resumes"]) == 1 and 0 < meta["resumes"][0] < 200, meta.get("resumes")
    assert [row["env_steps"] for row in read_eval_csv(out / "eval.csv")] == [0, 400, 800, 1200, 1600]
    for job in jobs:
        assert (root / job.run_id / "agent" / "config.json").is_file(), job.run_id
    again = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"0 done, {len(jobs)} skipped" in again.stderr, again.stderr[-2000:]
