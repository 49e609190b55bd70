"""Runs that cannot hurt the disk or the user: every fault of the reliability review, at tiny sizes.

Unrelated folders survive ``--overwrite``; checkpoints hold the filled buffer only, without pickle; opening a run
folder, a checkpoint or an artifact never unpickles (a sentinel file that hostile pickles would create never
appears); ``--resume`` refuses another run; kill -9 and full disks leave usable files and one-line errors;
hostile configs are refused before anything is allocated; NaN losses stop training; absurd arguments are one
line each.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch as th
from click.testing import CliRunner

from sb3_vpcpm.agents import load_agent, read_agent_config, save_agent
from sb3_vpcpm.algorithms import PixelSAC, TrainingDivergedError
from sb3_vpcpm.artifacts import CONFIG_NAME, WEIGHTS_NAME, load_encoder, save_encoder
from sb3_vpcpm.cli import main
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.pretraining.trainer import pretrain_encoder
from sb3_vpcpm.training import clear_run_folder, folder_bytes, train_agent

try:
    from conftest import random_dataset
except ImportError:  # tests/ imported as a package
    from tests.conftest import random_dataset

TINY = dict(task="cartpole-swingup", algo="rad", encoder=None, mode="finetune", env_steps=160, eval_freq=10_000,
            eval_episodes=1, render_profile="fast", progress_bar=False,
            algo_overrides=dict(batch_size=8, buffer_size=500, learning_starts=10, image_size=40, crop_size=32),
            policy_overrides=dict(net_arch=[16], features_extractor_kwargs={"n_filters": 4, "n_layers": 2}))
TINY_CLI = ["--task", "cartpole-swingup", "--env-steps", "160", "--eval-freq", "10000", "--eval-episodes", "1",
            "--render-profile", "fast", "--batch-size", "8", "--buffer-size", "500", "--learning-starts", "10",
            "--hidden", "16", "--quiet"]


def run(out, **changes):
    return train_agent(out=out, **{**TINY, **changes})


class Sentinel:
    """Unpickling this creates a file: what a hostile pickle would do instead of ``touch``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


# ---------------------------------------------------------------------------------------------- 1. overwrite
def test_overwrite_never_deletes_an_unrelated_folder(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a run folder"):
        run(mine, overwrite=True)
    result = CliRunner().invoke(main, ["train", *TINY_CLI, "--out", str(mine), "--overwrite"])
    assert result.exit_code == 1 and "not a run folder" in result.output
    assert (mine / "notes.txt").read_text() == "keep me"
    with pytest.raises(FileExistsError, match="not a run folder"):
        clear_run_folder(Path("/"))  # `--out /` used to reach rmtree('/')


def test_overwrite_deletes_only_what_the_run_wrote(tmp_path):
    out = tmp_path / "run"
    run(out)
    (out / "my-notes.txt").write_text("keep me")
    run(out, overwrite=True, seed=1)
    assert (out / "my-notes.txt").read_text() == "keep me"
    assert json.loads((out / "run.json").read_text())["seed"] == 1


def _dataset(path):
    return random_dataset(path)


PRETRAIN = dict(iterations=2, batch_size=8, image_size=40, n_filters=4, n_layers=2, progress=False)


def test_pretrain_never_clobbers_a_log_dir_it_did_not_write(tmp_path):
    data = _dataset(tmp_path / "data")
    logs = tmp_path / "logs"
    (logs / "tensorboard").mkdir(parents=True)
    (logs / "tensorboard" / "mine.txt").write_text("mine")
    (logs / "metrics.csv").write_text("my metrics")
    with pytest.raises(FileExistsError, match=r"metrics\.csv, tensorboard of another run"):  # not replaced
        pretrain_encoder(data, tmp_path / "enc", log_dir=logs, **PRETRAIN)
    with pytest.raises(FileExistsError, match="did not write"):
        pretrain_encoder(data, tmp_path / "enc", log_dir=logs, overwrite=True, **PRETRAIN)
    assert (logs / "metrics.csv").read_text() == "my metrics" and (logs / "tensorboard" / "mine.txt").exists()
    # Its own log dir it may replace.
    pretrain_encoder(data, tmp_path / "enc", log_dir=tmp_path / "own", **PRETRAIN)
    pretrain_encoder(data, tmp_path / "enc", log_dir=tmp_path / "own", overwrite=True, **PRETRAIN)


def test_pretrain_checks_out_before_any_work(tmp_path, monkeypatch):
    data = _dataset(tmp_path / "data")
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("keep me")
    monkeypatch.setattr("sb3_vpcpm.pretraining.trainer.VPCPMPretrainer.train",
                        lambda self: pytest.fail("trained before checking --out"))
    result = CliRunner().invoke(main, ["pretrain", "--data", str(data), "--out", str(tmp_path / "taken"),
                                       "--overwrite", "--iterations", "2", "--image-size", "40"])
    assert result.exit_code == 1 and "not an encoder artifact" in result.output
    assert (tmp_path / "taken" / "notes.txt").read_text() == "keep me"


# ---------------------------------------------------------------------------------------------- 2. disk
def test_checkpoints_hold_the_filled_buffer_once_without_pickle(tmp_path):
    out = tmp_path / "run"
    # The default 1e5 buffer: SB3's pickled checkpoint was 3.08 GB after 50 agent steps.
    overrides = {k: v for k, v in TINY["algo_overrides"].items() if k != "buffer_size"}
    run(out, env_steps=400, checkpoint_every=400, keep_buffer=True, algo_overrides=overrides)
    checkpoint = out / "checkpoint"
    assert read_agent_config(checkpoint)["settings"]["buffer_size"] == 100_000
    assert folder_bytes(checkpoint) < 2_000_000, folder_bytes(checkpoint)
    assert not list(out.rglob("*.pkl")) and not list(out.rglob("*.zip"))
    finished = tmp_path / "finished"
    run(finished, env_steps=400, algo_overrides=overrides)
    assert not (finished / "checkpoint").exists(), "a finished run drops its buffer"
    recorded = json.loads((finished / "run.json").read_text())["folder_bytes"]
    assert recorded == folder_bytes(finished) - (finished / "run.json").stat().st_size


# ---------------------------------------------------------------------------------------------- 3. pickle
def test_run_folders_and_checkpoints_are_opened_without_unpickling(tmp_path):
    out, sentinel = tmp_path / "run", tmp_path / "SENTINEL"
    run(out, keep_buffer=True, sb3_zip=True)
    (out / "model.zip").write_bytes(pickle.dumps(Sentinel(sentinel)))
    (out / "checkpoint" / "replay_buffer.pkl").write_bytes(pickle.dumps(Sentinel(sentinel)))
    result = CliRunner().invoke(main, ["evaluate", str(out), "--episodes", "1"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["evaluate", str(out / "model.zip"), "--episodes", "1"])
    assert result.exit_code == 1 and "--trust-pickle" in result.output
    run(out, resume=True, extend=True, env_steps=240)
    assert not sentinel.exists()


def test_an_agent_config_cannot_name_other_classes(tmp_path):
    out = tmp_path / "run"
    run(out)
    config = json.loads((out / "agent" / "config.json").read_text())
    config["policy_kwargs"]["features_extractor_class"] = {"class": "system"}
    (out / "agent" / "config.json").write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match="names the class 'system'"):
        load_agent(out / "agent")


# ---------------------------------------------------------------------------------------------- 4. resume
@pytest.mark.parametrize(("change", "setting"), [
    (dict(task="cartpole-balance"), "task"),
    # only the entries that differ, not the whole settings (about 1,500 characters)
    (dict(algo_overrides={**TINY["algo_overrides"], "batch_size": 16}),
     r"is another run \(settings\.batch_size: the run has 8, now 16\)\."),
    (dict(policy_overrides={**TINY["policy_overrides"], "net_arch": [32]}),
     r"is another run \(settings\.net_arch: the run has \[16\], now \[32\]\)\."),
    (dict(seed=3), "seed"),
    (dict(env_steps=320), "--extend"),
])
def test_resume_refuses_another_run(tmp_path, change, setting):
    out = tmp_path / "run"
    run(out, keep_buffer=True)
    before = {name: (out / name).read_bytes() for name in ("run.json", "eval.csv")}
    with pytest.raises(VPCPMError, match=setting):
        run(out, resume=True, **change)
    assert {name: (out / name).read_bytes() for name in before} == before


def test_resume_accumulates_wall_time_and_checkpoints_every_tenth(tmp_path, monkeypatch):
    from sb3_vpcpm import training

    saved = []
    real = training.save_checkpoint
    monkeypatch.setattr(training, "save_checkpoint", lambda model, folder, **kw: saved.append(model.num_timesteps)
                        or real(model, folder, **kw))
    out = tmp_path / "run"
    run(out, env_steps=800, keep_buffer=True)
    assert saved[:10] == [10 * i for i in range(1, 11)], "every 80 env steps (10 agent steps): a tenth of the run"
    first = json.loads((out / "run.json").read_text())["wall_time_s"]
    run(out, env_steps=880, resume=True, extend=True, keep_buffer=True)
    meta = json.loads((out / "run.json").read_text())
    assert meta["env_steps"] == 880 and meta["wall_time_s"] > first


class _Killed(Exception):
    pass


@pytest.mark.parametrize("gradient_steps", [1, 2])
def test_a_resumed_run_makes_the_updates_of_an_uninterrupted_one(tmp_path, monkeypatch, gradient_steps):
    """A checkpoint is written at the end of a rollout, before the gradient steps SB3 makes after it: the resumed
    run makes them first (one update was lost before, per resume)."""
    from sb3_vpcpm import training

    options = dict(checkpoint_every=80, algo_overrides={**TINY["algo_overrides"], "learning_starts": 5,
                                                        "gradient_steps": gradient_steps})
    whole = run(tmp_path / "whole", **options)
    assert whole._n_updates == (160 // 8 - 5) * gradient_steps
    real = training.save_checkpoint

    def save_then_die(model, folder, **kwargs):
        real(model, folder, **kwargs)
        raise _Killed  # the session ends right after the checkpoint at 80 env steps (10 agent steps)

    monkeypatch.setattr(training, "save_checkpoint", save_then_die)
    with pytest.raises(_Killed):
        run(tmp_path / "run", **options)
    assert read_agent_config(tmp_path / "run" / "checkpoint")["pending_gradient_steps"] == gradient_steps
    assert load_agent(tmp_path / "run" / "checkpoint")._n_updates == (10 - 5 - 1) * gradient_steps, (
        "the update after it is not in")
    monkeypatch.setattr(training, "save_checkpoint", real)
    resumed = run(tmp_path / "run", resume=True, **options)
    assert (resumed.num_timesteps, resumed._n_updates) == (whole.num_timesteps, whole._n_updates)


# ---------------------------------------------------------------------------------------------- 5. crashes, disks
KILL_DURING_FINAL_SAVE = """
import os, signal, sys
from pathlib import Path
from sb3_vpcpm import agents
from sb3_vpcpm.training import train_agent
real = agents.swap_in
def swap_in(staging, path):
    if Path(path).name == "agent":  # the final save: killed after the files are written, before they are in place
        os.kill(os.getpid(), signal.SIGKILL)
    real(staging, path)
agents.swap_in = swap_in
kwargs = {kwargs}
train_agent(out=sys.argv[1], **kwargs)
"""


def test_kill_9_during_the_final_save_leaves_the_checkpoint_and_no_broken_file(tmp_path):
    out = tmp_path / "run"
    kwargs = {**TINY, "checkpoint_every": 80}
    script = KILL_DURING_FINAL_SAVE.format(kwargs=repr(kwargs))
    result = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == -9, result.stderr[-2000:]
    assert not (out / "agent").exists()
    assert all(p.stat().st_size > 0 for p in out.rglob("*") if p.is_file()), "no 0-byte file"
    model = load_agent(out / "checkpoint", replay_buffer=False)  # the last checkpoint is complete
    assert model.num_timesteps == 10, "none at the last step: the run's end saves what it keeps"
    trained = read_agent_config(out / "checkpoint")["wall_time_s"]  # the killed session's time up to it
    assert trained > 0
    run(out, resume=True)  # and the run finishes from it
    assert (out / "agent" / "config.json").is_file()
    # The run's wall time counts the killed session up to its checkpoint (it was lost with the kill before).
    assert json.loads((out / "run.json").read_text())["wall_time_s"] > trained


@pytest.mark.parametrize("command", ["collect", "pretrain", "train"])
def test_a_full_disk_is_one_line_naming_the_path_and_leaves_no_temp_file(tmp_path, monkeypatch, command):
    data = _dataset(tmp_path / "data")
    real = os.fsync

    def full(fd):
        real(fd)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    args = {"collect": ["collect", "--task", "cartpole-swingup", "--transitions", "20", "--image-size", "32",
                        "--render-profile", "fast", "--out", str(tmp_path / "out")],
            "pretrain": ["pretrain", "--data", str(data), "--out", str(tmp_path / "out"), "--iterations", "2",
                         "--batch-size", "8", "--image-size", "40", "--no-progress"],
            "train": ["train", *TINY_CLI, "--out", str(tmp_path / "out")]}[command]
    monkeypatch.setattr(os, "fsync", full)
    result = CliRunner().invoke(main, args)
    monkeypatch.undo()
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.output.strip().splitlines()
    assert lines[-1].startswith("Error: [Errno 28] No space left on device") and str(tmp_path) in lines[-1]
    leftovers = [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp") or ".tmp-" in p.name]
    assert leftovers == []


# ---------------------------------------------------------------------------------------------- 6. hostile files
def _artifact(folder):
    th.manual_seed(0)
    return save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2), folder)


def _edit(folder, edit):
    path = folder / CONFIG_NAME
    config = json.loads(path.read_text())
    text = edit(config)
    path.write_text(text if isinstance(text, str) else json.dumps(config))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda c: c["architecture"].update(features_dim=40_000), r"features_dim must be an integer in \[1, 4096\]"),
    (lambda c: c["architecture"].update(n_layers=10**7), r"n_layers must be an integer in \[1, 16\]"),
    (lambda c: c["architecture"].update(features_dim=10**12), "features_dim must be"),
    (lambda c: c["architecture"].update(observation_shape=[9, 10**6, 10**6]), "image size must be"),
    (lambda c: c["architecture"].update(n_filters=512, observation_shape=[9, 1024, 1024]) or c.update(
        image_size=1024), "parameters, more than"),
    (lambda c: c["architecture"].update(extra=1), "exactly the keys"),
    (lambda c: "[" * 100_000 + "]" * 100_000, r"config\.json is not valid JSON"),
    (lambda c: '{"format": ' + "9" * 5000 + "}", r"config\.json is not valid JSON"),
])
def test_hostile_configs_are_refused_before_any_allocation(tmp_path, edit, message):
    folder = _artifact(tmp_path / "enc")
    _edit(folder, edit)
    with pytest.raises(VPCPMError, match=message):
        load_encoder(folder)


def test_non_finite_weights_links_fifos_and_devices_are_refused(tmp_path):
    encoder = PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2)
    with th.no_grad():
        encoder.head[0].weight[0, 0] = float("nan")
    with pytest.raises(VPCPMError, match="NaN or infinite weights"):
        load_encoder(save_encoder(encoder, tmp_path / "nan"))
    padded = _artifact(tmp_path / "padded")  # a valid header, then gigabytes (here 2 MiB) of trailing bytes
    with open(padded / WEIGHTS_NAME, "ab") as file:
        file.write(bytes(2 << 20))
    with pytest.raises(VPCPMError, match=r"more than the .* an artifact's encoder\.safetensors may have"):
        load_encoder(padded)
    outside = _artifact(tmp_path / "outside")
    linked = _artifact(tmp_path / "linked")
    (linked / WEIGHTS_NAME).unlink()
    (linked / WEIGHTS_NAME).symlink_to(outside / WEIGHTS_NAME)
    with pytest.raises(VPCPMError, match=r"symlink to .* outside the artifact folder"):
        load_encoder(linked)
    fifo = _artifact(tmp_path / "fifo")
    (fifo / WEIGHTS_NAME).unlink()
    os.mkfifo(fifo / WEIGHTS_NAME)
    with pytest.raises(VPCPMError, match="is a FIFO"):
        load_encoder(fifo)
    device = _artifact(tmp_path / "device")
    (device / CONFIG_NAME).unlink()
    try:
        os.mknod(device / CONFIG_NAME, stat.S_IFCHR | 0o600, os.makedev(1, 3))  # /dev/null's numbers
    except (PermissionError, OSError):
        pytest.skip("creating a device node needs privileges")
    with pytest.raises(VPCPMError, match="is a device"):
        load_encoder(device)


# ---------------------------------------------------------------------------------------------- 7. NaN in RL
def test_a_nan_loss_stops_training_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    real = PixelSAC.critic_loss

    def poisoned(self, data, target_q):
        loss, features = real(self, data, target_q)
        return (loss * float("nan"), features) if self._n_updates >= 15 else (loss, features)

    monkeypatch.setattr(PixelSAC, "critic_loss", poisoned)
    out = tmp_path / "run"
    with pytest.raises(TrainingDivergedError, match=r"critic loss is nan at update 15 \(25 agent steps\)"):
        run(out, env_steps=320, checkpoint_every=80)
    assert not (out / "agent").exists()
    good = load_agent(out / "checkpoint")
    assert good.num_timesteps == 20
    assert all(th.isfinite(p).all() for p in good.policy.parameters())


def test_debug_stops_at_an_inf_gradient_under_a_finite_loss(tmp_path, monkeypatch):
    """A finite loss can still give an inf gradient; ``debug=True`` (--debug) stops before that optimizer step,
    naming the parameter. Without it the step lands, and what meets the NaN weights first (the next action, or the
    next loss of a frozen encoder's heads) names them. A debug run's training env raises on NaN/inf (SB3's
    VecCheckNan)."""
    from stable_baselines3.common.vec_env import VecCheckNan, VecEnvWrapper

    env = run(tmp_path / "clean", env_steps=96, debug=True).env
    while isinstance(env, VecEnvWrapper) and not isinstance(env, VecCheckNan):
        env = env.venv
    assert isinstance(env, VecCheckNan) and env.raise_exception
    real = PixelSAC.critic_loss

    def poisoned(self, data, target_q):
        loss, features = real(self, data, target_q)
        if self._n_updates >= 15:
            loss.register_hook(lambda grad: grad * float("inf"))  # the value stays finite, the gradient does not
        return loss, features

    monkeypatch.setattr(PixelSAC, "critic_loss", poisoned)
    out = tmp_path / "run"
    with pytest.raises(TrainingDivergedError, match=r"critic loss gives a NaN/inf gradient for \S+ at update 15 "):
        run(out, env_steps=320, checkpoint_every=80, debug=True)
    good = load_agent(out / "checkpoint")
    assert good.num_timesteps == 20 and all(th.isfinite(p).all() for p in good.policy.parameters())
    # fine-tuned, the encoder the actor shares is NaN: the next action names the weights (torch's Normal would
    # refuse them unnamed)
    with pytest.raises(TrainingDivergedError, match=r"The weights critic\.features_extractor\.\S+ .* are NaN/inf at "
                                                    r"update 15 \(25 agent steps\), after a finite loss gave a NaN/inf "
                                                    "gradient: the last checkpoint"):
        run(tmp_path / "plain", env_steps=320, checkpoint_every=80)
    assert load_agent(tmp_path / "plain" / "checkpoint").num_timesteps == 20
    # frozen convs, the actor (its own projection) still acts: the next critic loss is the first NaN, and the message
    # names the weights too (the critic's projection first: it trains, frozen convs or not)
    with pytest.raises(TrainingDivergedError, match=r"The weights critic\.\S+ .* are NaN/inf at update 16 "
                                                    r"\(26 agent steps\) \(the critic loss is nan\), after a finite"):
        run(tmp_path / "frozen", env_steps=320, checkpoint_every=80, mode="frozen")


def test_an_action_error_with_finite_weights_is_not_called_divergence(tmp_path, monkeypatch):
    from stable_baselines3 import SAC

    def refuse(self, *args, **kwargs):
        raise ValueError("an env-side refusal")

    monkeypatch.setattr(SAC, "_sample_action", refuse)
    with pytest.raises(ValueError, match=r"^an env-side refusal$"):
        run(tmp_path / "run", env_steps=96)


# ---------------------------------------------------------------------------------------------- 8. absurd arguments
@pytest.mark.parametrize(("args", "message"), [
    (["--seed", "-1"], "seed must be an integer in"),
    (["--seed", str(2**70)], "seed must be an integer in"),
    (["--device", "potato"], "device='potato' is not a torch device"),
    (["--buffer-size", "1000000000"], "buffer_size must be an integer in"),
    (["--batch-size", "1000000000"], "batch_size must be an integer in"),
    (["--hidden", "1000000"], "net_arch must be widths in"),
    (["--env-steps", "1000000000000000"], "env_steps must be an integer in"),
])
def test_absurd_train_arguments_are_one_line_before_any_allocation(tmp_path, args, message):
    result = CliRunner().invoke(main, ["train", *TINY_CLI, "--out", str(tmp_path / "run"), *args])
    assert result.exit_code == 1 and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_absurd_image_sizes_and_buffers_are_refused(tmp_path):
    result = CliRunner().invoke(main, ["collect", "--task", "cartpole-swingup", "--image-size", "4096",
                                       "--out", str(tmp_path / "d")])
    assert result.exit_code == 1 and "image_size must be an integer in [16, 1024]" in result.output
    with pytest.raises(VPCPMError, match="image_size must be an integer in"):
        make_dmc_env("cartpole", "swingup", image_size=100_000)
    from sb3_vpcpm.buffers import PixelReplayBuffer

    env = make_dmc_env("cartpole", "swingup", image_size=84, render_profile="fast")
    with pytest.raises(VPCPMError, match=r"buffer_size=1000000000 needs .* GB for its frames alone"):
        PixelReplayBuffer(10**9, env.observation_space, env.action_space, device="cpu")


def test_learning_starts_beyond_the_run_warns(tmp_path):
    with pytest.warns(UserWarning, match="no update will happen"):
        run(tmp_path / "run", algo_overrides={**TINY["algo_overrides"], "learning_starts": 1000})
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        run(tmp_path / "ok")



# ---------------------------------------------------------------------------------------------- 9. review faults
def test_a_crash_inside_the_checkpoint_swap_loses_nothing(tmp_path):
    """Killed between swap_in's two renames, the last checkpoint sits aside: resume puts it back, and every
    leftover of an interrupted write is deleted (by resume and by --overwrite)."""
    out = tmp_path / "run"
    run(out, keep_buffer=True)
    aside = out / ".checkpoint.old-deadbeef"
    (out / "checkpoint").rename(aside)
    half_deleted = out / ".checkpoint.old-0badf00d"  # an earlier swap's leftover, newer but incomplete
    half_deleted.mkdir()
    (half_deleted / "config.json").write_text((aside / "config.json").read_text())
    (out / ".checkpoint.tmp-x1").mkdir()
    (out / ".eval.csv.abc123.tmp").write_text("partial")
    (out / ".unrelated").write_text("mine")
    run(out, resume=True, extend=True, env_steps=240)
    assert json.loads((out / "run.json").read_text())["resumes"] == [20], "resumed from the checkpoint put back"
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [".unrelated"]
    (out / ".agent.tmp-y2").mkdir()
    (out / ".run.json.zz.tmp").write_text("partial")
    run(out, overwrite=True)
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [".unrelated"]


def test_a_resumed_run_does_not_replay_its_first_episodes(tmp_path):
    from sb3_vpcpm import training

    out = tmp_path / "run"
    run(out, keep_buffer=True)
    record = json.loads((out / "run.json").read_text())
    settings = training.AgentSettings.from_dict(record["settings"])
    starts = []
    for resumed in (False, True):
        envs = training._make_envs("cartpole", "swingup", settings, "fast", 0, False)
        try:
            if resumed:
                model = training._resumed_model(envs, out, "cpu")
                assert model.seed == 0
                starts.append(model.env.reset())
            else:
                envs.train.seed(0)
                starts.append(envs.train.reset())
        finally:
            envs.close()
    assert not np.array_equal(starts[0], starts[1])
    assert training.resume_seed(0, 20) == training.resume_seed(0, 20) != training.resume_seed(0, 30)


def test_the_final_agent_keeps_the_learned_temperature(tmp_path):
    out = tmp_path / "run"
    model = run(out)
    learned = float(model.log_ent_coef.detach())
    assert learned != pytest.approx(float(np.log(0.1)))
    assert float(load_agent(out / "agent").log_ent_coef.detach()) == learned


def test_unsaveable_models_fail_before_training(tmp_path):
    with pytest.raises(TypeError, match="save_agent saves RAD and DrQ agents, got PixelSAC"):
        save_agent(PixelSAC("RADSACPolicy", make_dmc_env("cartpole", "swingup", image_size=40,
                                                         render_profile="fast"), crop_size=32, buffer_size=100),
                   tmp_path / "agent")
    overrides = {**TINY["policy_overrides"], "activation_fn": th.nn.ELU}
    with pytest.raises(TypeError, match="cannot be saved in an agent folder"):
        run(tmp_path / "run", policy_overrides=overrides)
    assert not (tmp_path / "run" / "checkpoint").exists() and not (tmp_path / "run" / "eval.csv").exists()


def test_non_finite_weights_are_never_checkpointed(tmp_path):
    """A finite loss with an inf gradient can leave NaN weights before any loss shows it: the checkpoint then
    refuses them and the previous one stays."""
    from sb3_vpcpm.training import save_checkpoint

    out = tmp_path / "run"
    run(out, keep_buffer=True)
    before = {p.name: p.read_bytes() for p in (out / "checkpoint").iterdir()}
    model = load_agent(out / "checkpoint", replay_buffer=True)
    with th.no_grad():
        model.critic.q_networks[0][0].weight[0, 0] = float("inf")
    with pytest.raises(TrainingDivergedError, match=r"are NaN/inf at update \d+ \(20 agent steps\)"):
        save_checkpoint(model, out / "checkpoint")
    assert {p.name: p.read_bytes() for p in (out / "checkpoint").iterdir()} == before


def test_a_damaged_replay_buffer_is_refused_on_resume(tmp_path):
    out = tmp_path / "run"
    run(out, keep_buffer=True)
    buffer = out / "checkpoint" / "replay_buffer.safetensors"
    data = bytearray(buffer.read_bytes())
    data[-1] ^= 0xFF
    buffer.write_bytes(bytes(data))
    load_agent(out / "checkpoint")  # the weights alone still load
    with pytest.raises(VPCPMError, match=r"replay_buffer\.safetensors does not match the sha256"):
        load_agent(out / "checkpoint", replay_buffer=True)


def test_the_replay_buffer_loaded_is_the_one_hashed(tmp_path, monkeypatch):
    """A buffer file replaced between its hash and its read must not load unverified: one read serves both, so
    damage written to the file just after the hash leaves what loads the verified contents."""
    import hashlib
    import types

    from sb3_vpcpm import agents

    out = tmp_path / "run"
    run(out, keep_buffer=True)
    buffer = out / "checkpoint" / "replay_buffer.safetensors"
    original = buffer.read_bytes()
    intact = load_agent(out / "checkpoint", replay_buffer=True).replay_buffer.state_arrays()
    damaged = []

    def hash_then_damage(data=b"", *args, **kwargs):
        digest = hashlib.sha256(data, *args, **kwargs)
        if bytes(data) == original and not damaged:
            corrupt = bytearray(original)
            corrupt[len(corrupt) // 2] ^= 0xFF  # in the frames (the last bytes may be a bool array's)
            buffer.write_bytes(bytes(corrupt))
            damaged.append(True)
        return digest

    monkeypatch.setattr(agents, "hashlib", types.SimpleNamespace(sha256=hash_then_damage))
    loaded = load_agent(out / "checkpoint", replay_buffer=True).replay_buffer.state_arrays()
    assert damaged, "the buffer's bytes were never hashed"
    assert loaded.keys() == intact.keys()
    assert all(np.array_equal(loaded[k], intact[k]) for k in intact), "a buffer loaded that was not the one hashed"
    monkeypatch.undo()
    with pytest.raises(VPCPMError, match="does not match the sha256"):  # and the damage itself is caught next time
        load_agent(out / "checkpoint", replay_buffer=True)


def test_an_agent_folder_set_aside_by_an_interrupted_save_is_named(tmp_path):
    out = tmp_path / "run"
    run(out)
    aside = out / ".agent.old-deadbeef"  # killed between swap_in's two renames
    (out / "agent").rename(aside)
    with pytest.raises(FileNotFoundError, match=r"interrupted and left the previous agent at .*\.agent\.old-deadbeef"):
        load_agent(out / "agent")
    aside.rename(out / "agent")  # what the message says to do
    assert load_agent(out / "agent").num_timesteps > 0


# ---------------------------------------------------------------------------------------------- 9. one writer
# A job still writing its folder, the one a second process is told to resume or replace (two sweeps on one root,
# a pretrain --resume while the first runs): the second must stop at once, naming the first, and work once the
# first is gone however it ended. Found when two sweeps resumed one encoder's log folder and interleaved its
# metrics.
HOLDER = """
import sys
import time
from sb3_vpcpm.pretraining.collect import collect_dataset
from sb3_vpcpm.pretraining.trainer import pretrain_encoder
from sb3_vpcpm.training import train_agent
job, out, data = sys.argv[1], sys.argv[2], sys.argv[3]
kwargs = {kwargs}
if job == "pretrain":
    pretrain_encoder(data, out, **{{**kwargs, "iterations": 10**7, "checkpoint_every": 1}})
elif job == "train":
    train_agent(out=out, **{{**kwargs, "env_steps": 10**6}})
else:
    collect_dataset("cartpole", "swingup", out, transitions=400, image_size=32, render_profile="fast",
                    progress=False)
"""
WRITING = {"pretrain": ("enc.train", "checkpoint.json"), "train": ("run", "run.json"),
           "collect": ("data", "manifest.json")}  # the folder a job writes, and its first file there


def _snapshot(folder):
    return {p.relative_to(folder): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("job", ["pretrain", "pretrain-overwrite", "train", "collect"])
def test_a_folder_another_process_is_writing_is_refused_until_it_ends(tmp_path, job):
    from sb3_vpcpm.fileio import FolderInUseError
    from sb3_vpcpm.pretraining.collect import collect_dataset

    data = _dataset(tmp_path / "source")
    holder_job = job.split("-")[0]
    folder = tmp_path / WRITING[holder_job][0]
    second = {
        "pretrain": lambda: pretrain_encoder(data, tmp_path / "enc", resume=True, **PRETRAIN),
        "pretrain-overwrite": lambda: pretrain_encoder(data, tmp_path / "enc", overwrite=True, **PRETRAIN),
        "train": lambda: run(folder, overwrite=True),
        "collect": lambda: collect_dataset("cartpole", "swingup", folder, transitions=400, image_size=32,
                                           render_profile="fast", progress=False, resume=True),
    }[job]
    script = HOLDER.format(kwargs=repr(PRETRAIN if holder_job == "pretrain" else TINY))
    out = tmp_path / "enc" if holder_job == "pretrain" else folder
    with open(tmp_path / "holder.log", "w") as log:
        holder = subprocess.Popen([sys.executable, "-c", script, holder_job, str(out), str(data)], stderr=log)
    try:
        deadline = time.monotonic() + 120
        while not (folder / WRITING[holder_job][1]).exists():
            assert holder.poll() is None, (tmp_path / "holder.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "the first job never started writing"
            time.sleep(0.05)
        holder.send_signal(signal.SIGSTOP)  # keeps its lock, cannot finish meanwhile
        time.sleep(0.2)  # a write in flight when it stopped lands before the snapshot
        before = _snapshot(folder)
        with pytest.raises(FolderInUseError, match=rf"{folder.name} is in use by a {holder_job} job \(pid "
                                                    rf"{holder.pid} on "):
            second()
        assert _snapshot(folder) == before, "the refused job changed the folder"
        assert holder.poll() is None, "the refused job stopped the first one"
    finally:
        holder.kill()
        holder.wait()
    second()  # the lock went with its process (killed with -9): nothing to clean up, the job goes on


# ---------------------------------------------------------------------------------------------- 9. wrong folders
def test_pretrain_refuses_a_log_dir_that_is_its_out_or_another_s_folder_before_training(tmp_path):
    data = _dataset(tmp_path / "data")
    with pytest.raises(VPCPMError, match="overlap"):  # it used to train, then fail to write the artifact
        pretrain_encoder(data, tmp_path / "enc", log_dir=tmp_path / "enc", **PRETRAIN)
    with pytest.raises(VPCPMError, match="overlap"):
        pretrain_encoder(data, tmp_path / "enc", log_dir=tmp_path / "enc" / "logs", **PRETRAIN)
    assert not (tmp_path / "enc").exists()
    artifact = _artifact(tmp_path / "artifact")
    before = {path.name: path.read_bytes() for path in artifact.iterdir()}
    result = CliRunner().invoke(main, ["pretrain", "--data", str(data), "--out", str(tmp_path / "other"),
                                       "--log-dir", str(artifact), "--iterations", "2", "--batch-size", "8",
                                       "--image-size", "40", "--no-progress"])
    assert result.exit_code == 1 and "which sb3-vpcpm pretrain did not write" in result.output, result.output
    assert {path.name: path.read_bytes() for path in artifact.iterdir()} == before  # nothing written into it
    assert not (tmp_path / "other").exists()
    # a log folder a trainer wrote, with a file of the user's beside its logs: --overwrite starts it afresh, and
    # keeps the file
    logs = tmp_path / "logs"
    pretrain_encoder(data, tmp_path / "enc", log_dir=logs, **PRETRAIN)
    (logs / "probe.json").write_text("mine")
    pretrain_encoder(data, tmp_path / "enc", log_dir=logs, overwrite=True, **PRETRAIN)
    assert (logs / "probe.json").read_text() == "mine" and (logs / "checkpoint.json").is_file()


def test_unknown_objective_options_are_refused_by_name_with_the_options(tmp_path):
    data = _dataset(tmp_path / "data")
    with pytest.raises(VPCPMError, match=r"'vpcpm' has no option 'bogus_key'.*its options: inverse_loss, target"):
        pretrain_encoder(data, tmp_path / "enc", objective_kwargs={"bogus_key": 1}, **PRETRAIN)
    with pytest.raises(VPCPMError, match="has no option 'forward_loss'"):  # vpcpm sets it itself
        pretrain_encoder(data, tmp_path / "enc", objective_kwargs={"forward_loss": "mse"}, **PRETRAIN)
    result = CliRunner().invoke(main, ["pretrain", "--data", str(data), "--out", str(tmp_path / "enc"),
                                       "--objective", "curl", "-O", "tau=0.1", "--no-progress"])
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
    assert "'curl' has no option 'tau'" in result.output and "encoder_tau, target_update_interval" in result.output
    assert not (tmp_path / "enc").exists()


def test_a_run_that_cannot_start_leaves_no_folder_and_bad_flags_are_refused(tmp_path):
    broken = _artifact(tmp_path / "broken")
    weights = broken / WEIGHTS_NAME
    weights.write_bytes(weights.read_bytes()[:100])  # truncated
    with pytest.raises(VPCPMError):
        run(tmp_path / "run", encoder=str(broken), mode="frozen")
    assert not (tmp_path / "run").exists()  # it used to leave an empty run folder
    import sb3_vpcpm.training as training

    def no_gl(*args, **kwargs):
        raise ImportError("no OpenGL")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(training, "_make_envs", no_gl)
        with pytest.raises(ImportError, match="no OpenGL"):
            run(tmp_path / "run")
    assert not (tmp_path / "run").exists()
    # a resume mismatch names each differing entry, one missing on a side too (never an empty list)
    assert training._differences("settings", {"a": 1}, {"a": 1, "b": None}) == (
        "settings.b: the run has no such entry, now None")
    with pytest.raises(VPCPMError, match="--extend trains a run further: pass it with --resume"):
        run(tmp_path / "run", extend=True)
    artifact = _artifact(tmp_path / "artifact")
    result = CliRunner().invoke(main, ["train", *TINY_CLI, "--out", str(artifact)])
    assert result.exit_code == 1 and "is not a run folder of sb3-vpcpm train" in result.output, result.output
    assert "--resume" not in result.output  # it used to advise --resume and --overwrite, which both fail here


def test_a_report_never_replaces_a_run_s_or_an_artifact_s_own_files(tmp_path):
    from sb3_vpcpm.report import build_report

    out = tmp_path / "run"
    run(out)
    other = tmp_path / "other"
    other.mkdir()
    (other / "run.json").write_text((out / "run.json").read_text())
    (other / "results.md").write_text("its own")
    artifact = _artifact(tmp_path / "artifact")
    for folder in (other, artifact):
        with pytest.raises(FileExistsError, match="choose another out_dir"):
            build_report([out], folder)
        result = CliRunner().invoke(main, ["report", str(out), "--out", str(folder)])
        assert result.exit_code == 1 and "choose another out_dir (--out)" in result.output, result.output
    assert (other / "results.md").read_text() == "its own" and not (artifact / "results.md").exists()
    md, _ = build_report([out], out)  # a run's own report (what train writes) stays allowed
    assert md == out / "results.md"
