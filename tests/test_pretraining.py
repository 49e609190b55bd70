"""The pretraining loop and its objectives, on tiny real dm_control datasets (48 px frames, 40 px crops)."""

from __future__ import annotations

import csv
import hashlib
import json
import math

import numpy as np
import pytest
import torch as th
from click.testing import CliRunner

from sb3_vpcpm.artifacts import encoder_weights, load_encoder
from sb3_vpcpm.augmentations import crop_at, shift_at
from sb3_vpcpm.cli.pretraining import pretrain_command
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.pretraining.collect import collect_dataset
from sb3_vpcpm.pretraining.dataset import DatasetError, load_dataset, write_dataset
from sb3_vpcpm.pretraining.objectives import OBJECTIVES, default_pretraining_lr
from sb3_vpcpm.pretraining.trainer import (
    CHECKPOINT_NAME,
    METRICS_NAME,
    NonFiniteLossError,
    VPCPMPretrainer,
    _view,
    default_checkpoint_every,
    load_checkpoint_encoder,
)

TINY = dict(batch_size=8, image_size=40, n_filters=8, progress=False, log_interval=1)


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "cartpole"
    return collect_dataset("cartpole", "swingup", path, transitions=60, image_size=48, render_profile="fast",
                           seed=0, progress=False)


@pytest.fixture(scope="module")
def reacher(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "reacher"
    return collect_dataset("reacher", "easy", path, transitions=40, image_size=48, render_profile="fast",
                           seed=0, progress=False)


def synthetic(path, *, image_size=48, render_profile="fast", episodes=((5, 1),)):
    spec = dict(domain="cartpole", task="swingup", image_size=image_size, frame_stack=3, action_repeat=8,
                camera_id=0, render_profile=render_profile)
    rng = np.random.default_rng(0)
    eps = [{"frames": rng.integers(0, 256, (n + 1, 3, image_size, image_size), dtype=np.uint8),
            "actions": rng.uniform(-1, 1, (n, a)).astype(np.float32)} for n, a in episodes]
    return write_dataset(path, eps, spec)


def state(trainer):
    return {k: v.detach().clone() for k, v in trainer.objective.state_dict().items()}


def metrics_rows(log_dir):
    with open(log_dir / METRICS_NAME, newline="") as handle:
        return list(csv.DictReader(handle))


# ---------------------------------------------------------------------------------------------- objectives
@pytest.mark.parametrize("name", sorted(OBJECTIVES))
def test_every_objective_trains_and_saves_a_loadable_artifact(name, cartpole, reacher, tmp_path):
    data = [cartpole, reacher] if name == "classification" else cartpole
    trainer = VPCPMPretrainer(data, name, iterations=3, log_dir=tmp_path / "log", **TINY)
    before = state(trainer)
    trainer.train()
    assert trainer.iteration == 3
    assert trainer.last_metrics and all(math.isfinite(v) for v in trainer.last_metrics.values())
    assert any(k.startswith("loss/") for k in trainer.last_metrics)
    assert "features/std_min" in trainer.last_metrics and "time/data_wait_fraction" in trainer.last_metrics
    assert not th.equal(before["encoder.head.0.weight"], trainer.encoder.head[0].weight.detach())

    out = trainer.save(tmp_path / "artifact")
    encoder, config = load_encoder(out)
    assert config["objective"]["name"] == name
    assert config["iterations"] == 3 and config["precision"] == trainer.precision
    assert config["dataset"]["fingerprint"] and config["image_size"] == 40
    assert config["pixel_spec"]["image_size"] == 48 and config["source"]["domain"] == "cartpole"
    for key, value in encoder.state_dict().items():
        assert th.equal(value, trainer.encoder.state_dict()[key].cpu())
    rows = metrics_rows(tmp_path / "log")
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    # the run's last checkpoint holds the same online encoder, for probing a run part way
    from_checkpoint, record = load_checkpoint_encoder(tmp_path / "log")
    assert record["iteration"] == 3 and record["pixel_spec"] == config["pixel_spec"]
    assert hashlib.sha256(encoder_weights(from_checkpoint)).hexdigest() == config["weights_sha256"]


def test_vpcpm_logits_are_batch_by_batch_and_row_shifted(cartpole):
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=1, precision="fp32", **TINY)
    batch = trainer._to_device(trainer._prepare_batch(0))
    objective = trainer.objective
    z_hat = objective.predict_next(objective.encoder(batch["obs"]), batch["actions"])
    logits = objective.compute_logits(z_hat, objective.encode_target(batch["next_obs"]))
    assert logits.shape == (8, 8) and logits.dtype == th.float32
    assert th.allclose(logits.max(dim=1).values, th.zeros(8))
    # Diagonal = f(z_hat_i, z_bar_i) with f(a, b) = a^T W b.
    z_bar = objective.encode_target(batch["next_obs"])
    raw = z_hat @ objective.similarity.W @ z_bar.T
    assert th.allclose(logits, raw - raw.max(dim=1, keepdim=True).values, atol=1e-5)


@pytest.mark.parametrize("target", ["ema", "online_detached"])
def test_vpcpm_target_gets_no_gradient(cartpole, target):
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=1, objective_kwargs={"target": target},
                              precision="fp32", **TINY)
    objective = trainer.objective
    batch = trainer._to_device(trainer._prepare_batch(0))
    assert not objective.encode_target(batch["next_obs"]).requires_grad
    loss, _ = objective.losses("forward", batch)
    loss.backward()
    if target == "ema":
        assert all(not p.requires_grad and p.grad is None for p in objective.target_encoder.parameters())
    else:
        assert not hasattr(objective, "target_encoder")
    # Only z_t carries gradient into the encoder: the same loss with z_bar from the encoder's output,
    # detached by hand, gives the same encoder gradient.
    grad = objective.encoder.head[0].weight.grad.clone()
    objective.zero_grad()
    z_t = objective.encoder(batch["obs"])
    z_bar = objective.encode_target(batch["next_obs"]).detach()
    logits = objective.compute_logits(objective.predict_next(z_t, batch["actions"]), z_bar)
    th.nn.functional.cross_entropy(logits, th.arange(8)).backward()
    assert th.allclose(grad, objective.encoder.head[0].weight.grad)


def test_ema_update_math(cartpole):
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=1, **TINY)
    objective = trainer.objective
    with th.no_grad():
        for p in objective.encoder.parameters():
            p.add_(th.randn_like(p))
    old = [p.detach().clone() for p in objective.target_encoder.parameters()]
    online = [p.detach().clone() for p in objective.encoder.parameters()]
    trainer.update_targets()
    for new, o, t in zip(objective.target_encoder.parameters(), online, old):
        assert th.allclose(new, 0.05 * o + 0.95 * t, atol=1e-6)
    assert objective.ema_pairs()[0][2] == 0.05


def test_each_optimizer_steps_only_its_parameters(cartpole):
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=1, **TINY)
    batch = trainer._to_device(trainer._prepare_batch(0))
    groups = {"forward": ("encoder.", "action_encoder.", "forward_model.", "similarity."),
              "inverse": ("encoder.", "inverse_model.")}
    assert set(trainer.optimizers) == set(groups) and trainer.objective.steps == ("forward", "inverse")
    for step in ("forward", "inverse"):
        before = dict(trainer.objective.named_parameters())
        before = {k: v.detach().clone() for k, v in before.items()}
        trainer.optimizer_step(step, batch)
        changed = {k for k, v in trainer.objective.named_parameters() if not th.equal(v, before[k])}
        owned = {k for k in before if k.startswith(groups[step])}
        assert changed <= owned, (step, changed - owned)
        # Every owned tensor with a non-zero gradient moved (an L1 gradient can cancel exactly in a tiny batch).
        moved = {k for k, p in trainer.objective.named_parameters() if p.grad is not None and p.grad.any()}
        assert moved & owned <= changed and {k for k in owned if k.startswith("encoder.")} <= changed
        assert {k.split(".")[0] for k in changed} == {prefix.rstrip(".") for prefix in groups[step]}


def test_inverse_model_learns_an_action_it_can_see(tmp_path):
    # Frame t+1 shows a bar at a column set by a_t: only a correct (s_t, a_t, s_t+1) alignment, crops that
    # keep the bar and gradients reaching the inverse model bring the L1 error far below E|a| = 0.5.
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(3):
        actions = rng.uniform(-1, 1, (40, 1)).astype(np.float32)
        frames = np.zeros((41, 3, 48, 48), np.uint8)
        for t, column in enumerate(np.round(16 + 15 * actions[:, 0]).astype(int)):
            frames[t + 1, :, :, column:column + 4] = 255
        episodes.append({"frames": frames, "actions": actions})
    spec = dict(domain="cartpole", task="swingup", image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    folder = write_dataset(tmp_path / "bars", episodes, spec)
    trainer = VPCPMPretrainer(folder, "idm", iterations=60, objective_kwargs={"inverse_hidden_dims": [64]},
                              **dict(TINY, batch_size=16, log_interval=10))
    trainer.train()
    assert trainer.last_metrics["inverse/mae"] < 0.3  # measured 0.13-0.16 over 4 seeds


# ---------------------------------------------------------------------------------------------- data
def test_shift_views_match_drq_random_shift():
    images = np.random.default_rng(2).integers(0, 256, (5, 9, 24, 24), dtype=np.uint8)
    shifted = _view(images, 24, "random", 4, np.random.default_rng(7), nhwc=False)
    rng = np.random.default_rng(7)
    top, left = rng.integers(0, 9, size=5), rng.integers(0, 9, size=5)
    # DrQ: replicate-pad by 4, then a 24x24 window at (top, left) of the padded image
    padded = np.pad(images, ((0, 0), (0, 0), (4, 4), (4, 4)), mode="edge")
    expected = np.stack([padded[i, :, y:y + 24, x:x + 24] for i, (y, x) in enumerate(zip(top, left))])
    assert np.array_equal(shifted, expected) and not np.array_equal(shifted, images)
    assert th.equal(th.from_numpy(shifted), shift_at(th.from_numpy(images), th.from_numpy(top), th.from_numpy(left), 4))
    assert np.array_equal(_view(images, 24, "center", 4, None, nhwc=False), images)


def test_shift_pretraining_on_84px_style_data(tmp_path):
    data = synthetic(tmp_path / "d", image_size=40, episodes=((6, 1), (5, 1)))
    with pytest.raises(VPCPMError, match=r"single offset.*augmentation='shift'"):
        VPCPMPretrainer(data, "vpcpm", iterations=1, **TINY)  # a 40-px crop of 40-px frames
    trainer = VPCPMPretrainer(data, "vpcpm", iterations=2, augmentation="shift",
                              **{k: v for k, v in TINY.items() if k != "image_size"})
    assert trainer.image_size == 40
    trainer.train()
    trainer.save(tmp_path / "enc")
    _, config = load_encoder(tmp_path / "enc")
    assert config["training"]["augmentation"]["name"] == "random_shift"
    assert config["training"]["augmentation"]["pad"] == 4 and config["image_size"] == 40
    none = VPCPMPretrainer(data, "vpcpm", iterations=1, augmentation="none", **TINY)
    assert none.run_config()["augmentation"]["name"] == "none"


def test_crops_match_crop_at_and_are_independent_per_view(cartpole):
    images = np.random.default_rng(1).integers(0, 256, (6, 9, 48, 48), dtype=np.uint8)
    crops = _view(images, 40, "random", 0, np.random.default_rng(5), nhwc=False)
    rng = np.random.default_rng(5)
    top, left = rng.integers(0, 9, size=6), rng.integers(0, 9, size=6)
    expected = crop_at(th.from_numpy(images), th.from_numpy(top), th.from_numpy(left), 40)
    assert th.equal(th.from_numpy(crops), expected)
    nhwc = _view(images, 40, "random", 0, np.random.default_rng(5), nhwc=True)
    assert np.array_equal(nhwc.transpose(0, 3, 1, 2), crops)
    assert np.array_equal(_view(images, 40, "center", 0, None, nhwc=False), images[:, :, 4:44, 4:44])

    for precision in ("fp32", "bf16"):
        scaled = VPCPMPretrainer(cartpole, "curl", iterations=1, precision=precision, **TINY)._scale(nhwc)
        reference = (th.from_numpy(crops).float() / 255).to(scaled.dtype)
        assert scaled.dtype == (th.bfloat16 if precision == "bf16" else th.float32)
        assert th.equal(scaled, reference) and scaled.is_contiguous(memory_format=th.channels_last)

    trainer = VPCPMPretrainer(cartpole, "curl", iterations=1, **TINY)
    batch = trainer._prepare_batch(0)
    assert batch["query"].is_contiguous(memory_format=th.channels_last)
    assert batch["query"].shape == (8, 9, 40, 40) and float(batch["query"].max()) <= 1.0
    assert not th.equal(batch["query"], batch["key"])  # two independent crops of the same frames
    again = trainer._prepare_batch(0)
    assert all(th.equal(batch[k], again[k]) for k in batch)
    assert not th.equal(batch["query"], trainer._prepare_batch(1)["query"])


# ---------------------------------------------------------------------------------------------- resume
def test_a_short_run_checkpoints_without_being_asked(cartpole, tmp_path):
    # a 625-iteration run at the former default (every 1000) never checkpointed, so a stop lost all of it
    assert [default_checkpoint_every(n) for n in (1, 30, 625, 10_000, 250_000)] == [1, 3, 62, 1000, 1000]
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=20, log_dir=tmp_path, **TINY)
    saved, save = [], trainer.save_checkpoint
    trainer.save_checkpoint = lambda: (saved.append(trainer.iteration), save())[1]
    trainer.train()
    assert saved == list(range(2, 21, 2))


@pytest.mark.parametrize("name", ["vpcpm", "vae"])
def test_resume_gives_identical_weights(name, cartpole, tmp_path):
    kwargs = dict(TINY, precision="fp32", seed=3)
    whole = VPCPMPretrainer(cartpole, name, iterations=6, **kwargs)
    whole.train()

    first = VPCPMPretrainer(cartpole, name, iterations=3, log_dir=tmp_path, checkpoint_every=3, **kwargs)
    first.train()
    second = VPCPMPretrainer(cartpole, name, iterations=6, log_dir=tmp_path, checkpoint_every=3, **kwargs)
    assert second.resume() == 3
    second.train()

    expected, got = state(whole), state(second)
    assert expected.keys() == got.keys()
    assert all(th.equal(expected[k], got[k]) for k in expected)
    for step, opt in whole.optimizers.items():
        for a, b in zip(opt.state.values(), second.optimizers[step].state.values()):
            assert all(th.equal(a[k], b[k]) for k in a)
    assert [int(r["iteration"]) for r in metrics_rows(tmp_path)] == [1, 2, 3, 4, 5, 6]
    assert json.loads((tmp_path / CHECKPOINT_NAME).read_text())["iteration"] == 6


def test_an_artifact_written_from_a_checkpoint_keeps_the_final_metrics(cartpole, tmp_path):
    # models/cartpole-swingup was written by resuming its 6000-iteration checkpoint with --iterations 6000:
    # no iteration ran, and its card lost the "Final training metrics" of the run
    kwargs = dict(TINY, precision="fp32", seed=3, log_interval=2)
    run = VPCPMPretrainer(cartpole, "vpcpm", iterations=4, log_dir=tmp_path / "run", checkpoint_every=2, **kwargs)
    run.train()
    run.save(tmp_path / "whole")
    expected = load_encoder(tmp_path / "whole")[1]["training"]["final_metrics"]
    assert expected and "loss/forward" in expected

    again = VPCPMPretrainer(cartpole, "vpcpm", iterations=4, log_dir=tmp_path / "run", checkpoint_every=2, **kwargs)
    assert again.resume() == 4
    again.train()  # nothing left to run
    again.save(tmp_path / "from-checkpoint")
    _, config = load_encoder(tmp_path / "from-checkpoint")
    assert config["training"]["final_metrics"] == expected
    assert "## Final training metrics" in (tmp_path / "from-checkpoint" / "README.md").read_text()


def test_resume_refuses_other_settings_and_fresh_runs_refuse_to_clobber(cartpole, tmp_path):
    VPCPMPretrainer(cartpole, "vpcpm", iterations=2, log_dir=tmp_path, **TINY).train()
    saved = (tmp_path / CHECKPOINT_NAME).read_bytes()
    with pytest.raises(VPCPMError, match="lr"):
        VPCPMPretrainer(cartpole, "vpcpm", iterations=4, log_dir=tmp_path, lr=5e-4, **TINY).resume()
    with pytest.raises(FileExistsError, match="resume"):
        VPCPMPretrainer(cartpole, "vpcpm", iterations=4, log_dir=tmp_path, **TINY).train()
    assert (tmp_path / CHECKPOINT_NAME).read_bytes() == saved
    with pytest.raises(FileNotFoundError, match="resume"):
        VPCPMPretrainer(cartpole, "vpcpm", iterations=4, log_dir=tmp_path / "new", **TINY).resume()


# ---------------------------------------------------------------------------------------------- precision
def test_bf16_losses_track_fp32(cartpole, tmp_path):
    losses = {}
    for precision in ("fp32", "bf16"):
        trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=4, precision=precision, seed=1,
                                  log_dir=tmp_path / precision, **TINY)
        assert trainer.precision == precision
        trainer.train()
        rows = metrics_rows(tmp_path / precision)
        losses[precision] = np.array([[float(r["loss/forward"]), float(r["loss/inverse"])] for r in rows])
    assert losses["fp32"].shape == (4, 2)
    relative = np.abs(losses["bf16"] - losses["fp32"]) / np.abs(losses["fp32"])
    # Measured here: forward within 0.6%, inverse (an L1 over 8 samples, more sensitive) within 4%.
    assert relative[:, 0].max() < 0.02 and relative[:, 1].max() < 0.1, relative


def test_auto_precision_is_recorded(cartpole):
    trainer = VPCPMPretrainer(cartpole, "idm", iterations=1, **TINY)
    assert trainer.precision in ("fp32", "bf16") and trainer.device.type in ("cpu", "cuda")
    assert trainer.artifact_config()["precision"] == trainer.precision


# ---------------------------------------------------------------------------------------------- failures
def test_non_finite_loss_names_the_iteration_and_keeps_the_checkpoint(cartpole, tmp_path):
    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=3, log_dir=tmp_path, checkpoint_every=2, **TINY)
    trainer.train()
    checkpoint = (tmp_path / CHECKPOINT_NAME).read_bytes()
    with th.no_grad():
        trainer.objective.forward_model[0].weight.fill_(float("nan"))
    trainer.iterations = 5
    with pytest.raises(NonFiniteLossError, match=r"forward loss .* nan at iteration 4 of 5.*iteration 3"):
        trainer.train()
    assert (tmp_path / CHECKPOINT_NAME).read_bytes() == checkpoint
    resumed = VPCPMPretrainer(cartpole, "vpcpm", iterations=5, log_dir=tmp_path, **TINY)
    assert resumed.resume() == 3
    assert all(th.isfinite(p).all() for p in resumed.objective.parameters())


def test_empty_dataset(tmp_path):
    folder = synthetic(tmp_path / "empty", episodes=())
    with pytest.raises(DatasetError, match="empty"):
        VPCPMPretrainer(folder, "vpcpm", **TINY)


def test_frames_smaller_than_the_crop(cartpole):
    with pytest.raises(VPCPMError, match=r"48x48, smaller than the crop image_size=64"):
        VPCPMPretrainer(cartpole, "vpcpm", **dict(TINY, image_size=64))


@pytest.mark.parametrize("other", [dict(render_profile="paper"), dict(image_size=56)])
def test_datasets_that_disagree(cartpole, tmp_path, other):
    folder = synthetic(tmp_path / "other", **other)
    with pytest.raises(DatasetError, match="same --image-size and --render-profile"):
        VPCPMPretrainer([cartpole, folder], "classification", **TINY)
    with pytest.raises(DatasetError, match="same --image-size and --render-profile"):
        VPCPMPretrainer([load_dataset(cartpole), load_dataset(folder)], "classification", **TINY)


def test_classification_batches_are_balanced_and_labelled_by_dataset(cartpole, reacher):
    trainer = VPCPMPretrainer([cartpole, reacher], "classification", **dict(TINY, batch_size=9))
    batch = trainer._prepare_batch(0)
    assert batch["labels"].tolist() == [0] * 5 + [1] * 4 and "actions" not in batch
    assert trainer.lr == 3e-4 and trainer.iterations == 100  # defaults: Section 5.6, as many as transitions
    assert VPCPMPretrainer(cartpole, "vpcpm", **TINY).lr == 1e-3  # the paper's lr outside walker/cheetah
    assert (default_pretraining_lr("walker"), default_pretraining_lr("cheetah")) == (1e-4, 2e-4)


def test_wrong_number_of_datasets_and_unknown_objective(cartpole, reacher):
    with pytest.raises(VPCPMError, match="only the classification objective"):
        VPCPMPretrainer([cartpole, reacher], "vpcpm", **TINY)
    with pytest.raises(VPCPMError, match="at least 2 datasets"):
        VPCPMPretrainer(cartpole, "classification", **TINY)
    with pytest.raises(VPCPMError, match="choose one of"):
        VPCPMPretrainer(cartpole, "pc3", **TINY)


def test_existing_artifact_is_not_overwritten(cartpole, tmp_path):
    trainer = VPCPMPretrainer(cartpole, "idm", iterations=1, **TINY)
    out = trainer.save(tmp_path / "artifact")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    trainer.train()
    with pytest.raises(FileExistsError, match="overwrite"):
        trainer.save(out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    trainer.save(out, overwrite=True)
    assert load_encoder(out)[1]["iterations"] == 1


# ---------------------------------------------------------------------------------------------- CLI
def test_pretrain_command(cartpole, tmp_path):
    out = tmp_path / "models" / "cartpole"
    args = ["--data", str(cartpole), "--objective", "cfdm", "--out", str(out), "--iterations", "2",
            "--batch-size", "8", "--image-size", "40", "--precision", "fp32", "--no-progress",
            "-O", "target=online_detached", "-O", "encoder_tau=0.1"]
    result = CliRunner().invoke(pretrain_command, args)
    assert result.exit_code == 0, result.output
    _, config = load_encoder(out)
    assert config["objective"]["hyperparameters"]["target"] == "online_detached"
    assert config["iterations"] == 2 and config["precision"] == "fp32"
    assert (tmp_path / "models" / "cartpole.train" / CHECKPOINT_NAME).exists()

    again = CliRunner().invoke(pretrain_command, args)
    assert again.exit_code != 0 and "--overwrite" in again.output
    resumed = CliRunner().invoke(pretrain_command, [*args[:7], "3", *args[8:], "--resume", "--overwrite"])
    assert resumed.exit_code == 0, resumed.output
    assert load_encoder(out)[1]["iterations"] == 3
    bad = CliRunner().invoke(pretrain_command, [*args[:3], "vpcpm", *args[4:], "--overwrite", "--resume"])
    assert bad.exit_code != 0 and "other settings" in bad.output


# ---------------------------------------------------------------------------------------------- precision, cadence
def test_infonce_logits_are_fp32_inside_a_bf16_region():
    """Without a temperature the logits grow with the features; in bf16 a synthetic check erred by up to 0.85."""
    from sb3_vpcpm.pretraining.objectives import BilinearSimilarity, info_nce

    th.manual_seed(0)
    similarity = BilinearSimilarity(50)
    anchors, positives = th.rand(128, 50) * 2 - 1, th.rand(128, 50) * 2 - 1
    with th.no_grad():
        reference = anchors @ (similarity.W @ positives.T)
        reference = reference - reference.max(dim=1, keepdim=True).values
        with th.autocast("cpu", dtype=th.bfloat16):
            logits = similarity(anchors.bfloat16(), positives.bfloat16())
            loss, _ = info_nce(logits)
    assert logits.dtype == th.float32 and loss.dtype == th.float32
    # the only difference left is the bf16 rounding of the inputs, not of the products
    expected = anchors.bfloat16().float() @ (similarity.W @ positives.bfloat16().float().T)
    expected = expected - expected.max(dim=1, keepdim=True).values
    assert (logits - expected).abs().max() < 1e-3 < (reference.bfloat16().float() - reference).abs().max()


@pytest.mark.parametrize(("objective", "interval"), [("vpcpm", 2), ("curl", 2), ("atc", 3)])
def test_ema_targets_move_every_target_update_interval(cartpole, objective, interval):
    kwargs = {} if interval == 2 else {"target_update_interval": interval}
    trainer = VPCPMPretrainer(cartpole, objective, iterations=7, objective_kwargs=kwargs, **TINY)
    assert trainer.objective.target_update_interval == interval
    assert trainer.objective.hyperparameters()["target_update_interval"] == interval
    moved = []
    for iteration in range(7):
        before = trainer.objective.target_encoder.head[0].weight.clone()
        trainer.train_step(trainer._prepare_batch(iteration))
        trainer.iteration += 1
        moved.append(not th.equal(before, trainer.objective.target_encoder.head[0].weight))
    # iteration 0 blends two equal encoders (no change); then every interval-th iteration moves the target
    assert moved == [i % interval == 0 and i > 0 for i in range(7)]


# ---------------------------------------------------------------------------------------------- numerical guards
def test_an_absurd_learning_rate_stops_the_run_naming_the_iteration(cartpole):
    """lr 1e4 used to finish "successfully" with feature std 0.0 and inf Adam states."""
    from sb3_vpcpm.pretraining.trainer import RepresentationCollapseError

    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=300, lr=1e4, collapse_patience=5, **TINY)
    with pytest.raises((RepresentationCollapseError, NonFiniteLossError), match=r"at iteration \d+ of 300"):
        trainer.train()
    assert trainer.iteration < 300


def test_collapse_and_non_finite_states_are_caught(cartpole):
    from sb3_vpcpm.pretraining.trainer import RepresentationCollapseError

    trainer = VPCPMPretrainer(cartpole, "vpcpm", iterations=10, collapse_patience=3, **TINY)
    for _ in range(2):
        trainer._check_collapse({"features/std_mean": 0.0})
    trainer._check_collapse({"features/std_mean": 0.5})  # recovered: the count starts again
    for _ in range(2):
        trainer._check_collapse({"features/std_mean": 1e-7})
    with pytest.raises(RepresentationCollapseError, match=r"collapsed.*for 3 iterations"):
        trainer._check_collapse({"features/std_mean": 1e-7})
    trainer.train_step(trainer._prepare_batch(0))
    state = next(iter(trainer.optimizers["inverse"].state.values()))
    state["exp_avg_sq"].fill_(float("inf"))
    with pytest.raises(NonFiniteLossError, match="inverse optimizer of vpcpm holds NaN or infinite"):
        trainer._check_finite_state("inverse")


def test_non_finite_actions_are_a_data_error_naming_the_file(tmp_path):
    data = synthetic(tmp_path / "d", episodes=((5, 1), (4, 1)))
    path = data / "episode_000001.npz"
    with np.load(path) as episode:
        arrays = dict(episode)
    arrays["actions"][2, 0] = np.nan
    from sb3_vpcpm.pretraining.dataset import encode_episode

    path.write_bytes(encode_episode(arrays))
    with pytest.raises(DatasetError, match=r"episode_000001\.npz: actions hold NaN.*row 2"):
        load_dataset(data, verify=False)
