"""The ridge probe: a synthetic dataset whose answer is known, a hand-set encoder, and a tiny real cartpole run."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
import torch as th
from click.testing import CliRunner

from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME, WEIGHTS_NAME, load_encoder, save_encoder
from sb3_vpcpm.augmentations import center_crop
from sb3_vpcpm.cards import card_text
from sb3_vpcpm.cli.pretraining import probe_command
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.pretraining.collect import collect_dataset
from sb3_vpcpm.pretraining.dataset import DatasetError, load_dataset, write_dataset
from sb3_vpcpm.pretraining.probe import (
    DEFAULT_ALPHA,
    RIDGE_ALPHAS,
    ProbeResult,
    _ridge_predict,
    _select_alpha,
    encode_frames,
    probe_encoder,
    r2_score,
    random_encoder_like,
    split_episodes,
    write_probe_to_artifact,
)
from sb3_vpcpm.pretraining.trainer import CHECKPOINT_NAME, VPCPMPretrainer, load_checkpoint_encoder

RENDER, CROP, STACK = 24, 14, 2
SPEC = dict(domain="cartpole", task="swingup", image_size=RENDER, frame_stack=STACK, action_repeat=8, camera_id=0,
            render_profile="fast")




def colour_dataset(path, *, n_episodes=8, length=24, seed=0, **spec):
    """Frames whose central CROPxCROP window is one colour (r, g, b), the border another, independent one.

    States: r/255 and g/255 (exactly readable from the newest frame's centre), Gaussian noise (unreadable),
    and a constant (R^2 undefined). Blue and the border are distractors.
    """
    rng = np.random.default_rng(seed)
    size = spec.get("image_size", RENDER)
    top = (size - CROP) // 2
    episodes = []
    for _ in range(n_episodes):
        colours = rng.integers(0, 256, (length + 1, 3), dtype=np.uint8)
        borders = rng.integers(0, 256, (length + 1, 3), dtype=np.uint8)
        frames = np.broadcast_to(borders[:, :, None, None], (length + 1, 3, size, size)).copy()
        frames[:, :, top:top + CROP, top:top + CROP] = colours[:, :, None, None]
        states = np.stack([colours[:, 0] / 255, colours[:, 1] / 255, rng.normal(size=length + 1),
                           np.full(length + 1, 0.5)], axis=1).astype(np.float32)
        episodes.append({"frames": frames, "actions": rng.uniform(-1, 1, (length, 1)).astype(np.float32),
                         "states": states})
    return write_dataset(path, episodes, {**SPEC, **spec})


def colour_encoder() -> PixelEncoder:
    """An encoder whose features 0 and 1 are affine in the newest frame's central red and green (up to tanh's
    curvature, which costs ~2e-5 of R^2).

    One conv layer averages each channel of the newest frame; the head averages over positions. LayerNorm
    would rescale the features with their spread, so two constant features of +-1000 dominate its std
    (making it constant to 1e-6) and get zero gain; the small gains of the signal features keep tanh linear.
    """
    encoder = PixelEncoder((3 * STACK, CROP, CROP), features_dim=4, n_filters=3, n_layers=1)
    conv, linear, norm = encoder.convs[0], encoder.head[0], encoder.head[1]
    positions = encoder.conv_output_shape[1] * encoder.conv_output_shape[2]
    with th.no_grad():
        conv.weight.zero_()
        conv.bias.zero_()
        for c in range(3):
            conv.weight[c, 3 * (STACK - 1) + c] = 1 / 9
        linear.weight.zero_()
        linear.weight[0, :positions] = 1 / positions
        linear.weight[1, positions:2 * positions] = 1 / positions
        linear.bias.copy_(th.tensor([0.0, 0.0, 1000.0, -1000.0]))
        norm.weight.copy_(th.tensor([10.0, 10.0, 0.0, 0.0]))
        norm.bias.zero_()
    return encoder


@pytest.fixture(scope="module")
def colours(tmp_path_factory):
    return load_dataset(colour_dataset(tmp_path_factory.mktemp("data") / "colours"))


@pytest.fixture(scope="module")
def colour_result(colours):
    return probe_encoder(colour_encoder(), colours, holdout_fraction=0.25, device="cpu", precision="fp32")


def save_artifact(path, encoder, pixel_spec, card=None):
    return save_encoder(encoder, path, {"pixel_spec": dict(pixel_spec), "objective": {"name": "vpcpm"}},
                        model_card=card)


# ---------------------------------------------------------------------------------------------- known answer
def test_known_answer(colour_result):
    r2 = colour_result.r2
    assert r2[0] > 0.9999 and r2[1] > 0.9999, r2
    assert r2[2] < 0.05, "pure noise must not be predictable"
    assert math.isnan(r2[3]), "a constant state has no R^2"
    assert colour_result.r2_mean == pytest.approx(np.mean(r2[:3]))
    random_r2 = colour_result.random_r2
    assert random_r2 is not None and len(random_r2) == 4 and math.isnan(random_r2[3])
    assert random_r2[2] < 0.05
    # Random convolutions mix in blue and the older frame, and LayerNorm is not linear for them.
    assert colour_result.random_r2_mean < colour_result.r2_mean
    assert colour_result.alpha_selection == "cv" and colour_result.alpha in RIDGE_ALPHAS
    # cartpole has 5 state dimensions, this synthetic data 4: names fall back to indices
    assert colour_result.state_names == [f"state[{i}]" for i in range(4)]


def test_wrong_crop_or_stack_order_would_be_seen(colours):
    """The fixture discriminates: read the oldest frame of the stack, or a corner crop, and R^2 collapses."""
    oldest = colour_encoder()
    with th.no_grad():
        oldest.convs[0].weight.copy_(oldest.convs[0].weight.roll(-3 * (STACK - 1), dims=1))
    assert max(probe_encoder(oldest, colours, random_baseline=False).r2[:2]) < 0.9
    frames = colours.episode_frame_indices([0])
    obs, states = colours.observations(frames)
    corner = th.from_numpy(obs[..., :CROP, :CROP]).float() / 255
    with th.no_grad():
        features = colour_encoder()(corner).double().numpy()
    fit = _ridge_predict(features, states[:, :2].astype(np.float64), features, [1e-6])[0]
    assert r2_score(states[:, :2], fit).max() < 0.9


def test_features_are_center_crops_scaled_once(colours):
    encoder = colour_encoder()
    frames = np.array([0, 3, 30, 199])
    (features,) = encode_frames([encoder], colours, frames, batch_size=3)
    obs, _ = colours.observations(frames)
    with th.no_grad():
        expected = encoder(center_crop(th.from_numpy(obs), CROP).float() / 255).numpy()
    # Signal features are ~1e-2: dividing by 255 twice (or not at all) would be far off.
    np.testing.assert_allclose(features, expected, rtol=0, atol=1e-6)
    assert np.abs(features[:, :2]).max() > 1e-3


def test_bf16_tracks_fp32(colours, colour_result):
    result = probe_encoder(colour_encoder(), colours, holdout_fraction=0.25, device="cpu", precision="bf16",
                           random_baseline=False)
    assert result.precision == "bf16"
    assert result.r2[0] > 0.99 and result.r2[1] > 0.99


# ---------------------------------------------------------------------------------------------- split and ridge
def test_split_by_episode(colours, colour_result):
    train, test = colour_result.train_episodes, colour_result.test_episodes
    assert len(test) == 2 and sorted(train + test) == list(range(colours.num_episodes))
    assert not set(train) & set(test)
    assert colour_result.n_train_frames == int((colours.episode_lengths[train] + 1).sum())
    assert colour_result.n_test_frames == int((colours.episode_lengths[test] + 1).sum())
    train_frames = colours.episode_frame_indices(train)
    assert not set(colours.frame_episode[train_frames].tolist()) & set(test)


@pytest.mark.parametrize("n, fraction", [(2, 0.2), (2, 0.9), (3, 0.2), (10, 0.3), (201, 0.2)])
def test_split_episodes(n, fraction):
    train, test = split_episodes(n, fraction, seed=3)
    assert len(train) >= 1 and len(test) >= 1 and len(train) + len(test) == n
    assert sorted(np.concatenate([train, test]).tolist()) == list(range(n))
    assert list(train) == sorted(train) and list(test) == sorted(test)
    again = split_episodes(n, fraction, seed=3)
    assert np.array_equal(again[0], train) and np.array_equal(again[1], test)


def test_split_refuses_bad_input():
    with pytest.raises(DatasetError, match="at least 2 episodes"):
        split_episodes(1, 0.2)
    with pytest.raises(VPCPMError, match="holdout_fraction"):
        split_episodes(5, 1.0)


def test_deterministic_with_seed(colours, colour_result):
    def stable(result):
        return {k: v for k, v in result.to_dict().items() if k != "wall_time_s"}

    again = probe_encoder(colour_encoder(), colours, holdout_fraction=0.25, device="cpu", precision="fp32")
    assert stable(again) == stable(colour_result)
    other = probe_encoder(colour_encoder(), colours, holdout_fraction=0.25, device="cpu", precision="fp32", seed=1)
    assert other.test_episodes != colour_result.test_episodes
    assert random_encoder_like(colour_encoder(), 0).state_dict()["convs.0.weight"].equal(
        random_encoder_like(colour_encoder(), 0).state_dict()["convs.0.weight"])


def test_ridge_matches_least_squares_and_r2():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 6)) * [1, 10, 0.1, 1, 1, 1]
    y = x @ rng.normal(size=(6, 2)) + [3.0, -1.0]
    x_eval = rng.normal(size=(50, 6))
    prediction = _ridge_predict(x, y, x_eval, [0.0, 1e6])
    design = np.c_[x, np.ones(len(x))]
    coefficients = np.linalg.lstsq(design, y, rcond=None)[0]
    np.testing.assert_allclose(prediction[0], np.c_[x_eval, np.ones(50)] @ coefficients, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(prediction[1], np.broadcast_to(y.mean(0), (50, 2)), atol=0.05)  # shrunk to the mean
    assert r2_score(y, y).tolist() == [1.0, 1.0]
    np.testing.assert_allclose(r2_score(y, np.broadcast_to(y.mean(0), y.shape)), 0.0, atol=1e-12)
    assert math.isnan(r2_score(np.ones((5, 1)), np.zeros((5, 1)))[0])


def test_alpha_cross_validated_over_held_out_episodes():
    rng = np.random.default_rng(0)
    x, groups = rng.normal(size=(300, 20)), np.repeat(np.arange(10), 30)
    # Only out-of-fold errors make noise targets want a strong penalty (in-fold errors want none).
    assert _select_alpha(x, rng.normal(size=(300, 2)), groups, seed=0) >= 100
    assert _select_alpha(x, x[:, :2] * 3 + 1, groups, seed=0) == min(RIDGE_ALPHAS)
    assert _select_alpha(x, x[:, :2], np.zeros(300), seed=0) == DEFAULT_ALPHA  # one episode: no folds


def test_max_frames_and_fixed_alpha(colours):
    result = probe_encoder(colour_encoder(), colours, ridge_alpha=1e-3, max_frames=40, random_baseline=False)
    assert result.n_train_frames == 40 and result.n_test_frames == 40
    assert result.alpha == 1e-3 and result.alpha_selection == "fixed" and result.random_r2 is None
    assert result.r2[0] > 0.999
    assert "random R^2" not in result.to_markdown()


def test_to_dict_and_markdown(colour_result):
    record = colour_result.to_dict()
    text = json.dumps(record, allow_nan=False)
    assert json.loads(text)["r2"][3] is None and record["n_test_episodes"] == 2
    assert set(record) >= {"r2_mean", "random_r2_mean", "r2", "random_r2", "dataset_fingerprint", "dataset_task",
                           "n_test_frames", "n_train_frames", "alpha"}
    markdown = colour_result.to_markdown()
    assert "| **mean** |" in markdown and "random R^2" in markdown and f"{colour_result.r2[0]:.3f}" in markdown
    assert len([line for line in markdown.splitlines() if line.startswith("| ")]) == 2 + 4


# ---------------------------------------------------------------------------------------------- bad input
def test_refuses_other_render_profile(tmp_path, colours):
    artifact = save_artifact(tmp_path / "enc", colour_encoder(), {**SPEC, "render_profile": "paper"})
    with pytest.raises(VPCPMError, match=r"render_profile='paper'.*render_profile='fast'"):
        probe_encoder(artifact, colours)


def test_refuses_small_images_and_other_frame_stack(tmp_path):
    small = colour_dataset(tmp_path / "small", n_episodes=2, length=3, image_size=CROP - 2)
    with pytest.raises(VPCPMError, match=f"{CROP}x{CROP}.*{CROP - 2}x{CROP - 2}"):
        probe_encoder(colour_encoder(), small)
    stacked = colour_dataset(tmp_path / "stacked", n_episodes=2, length=3, frame_stack=3)
    with pytest.raises(VPCPMError, match="frame_stack=3"):
        probe_encoder(colour_encoder(), stacked)
    single = colour_dataset(tmp_path / "single", n_episodes=1, length=3)
    with pytest.raises(DatasetError, match="at least 2 episodes"):
        probe_encoder(colour_encoder(), single)
    with pytest.raises(VPCPMError, match="ridge_alpha"):
        probe_encoder(colour_encoder(), single, ridge_alpha=-1.0)


def test_warns_for_another_task(tmp_path, colours):
    artifact = save_artifact(tmp_path / "enc", colour_encoder(), {**SPEC, "domain": "walker", "task": "walk"})
    with pytest.warns(UserWarning, match="walker-walk.*cartpole-swingup"):
        result = probe_encoder(artifact, colours, random_baseline=False)
    assert result.r2[0] > 0.9999


# ---------------------------------------------------------------------------------------------- artifact
def test_write_probe_to_artifact(tmp_path, colours, colour_result):
    card = "# My encoder\n\nNotes.\n\n## Probe\n\nold numbers\n\n## Usage\n\nload it\n"
    artifact = save_artifact(tmp_path / "enc", colour_encoder(), SPEC, card=card)
    weights = (artifact / WEIGHTS_NAME).read_bytes()
    result = probe_encoder(artifact, colours, holdout_fraction=0.25, precision="fp32")
    assert result.r2 == pytest.approx(colour_result.r2, nan_ok=True, abs=1e-9)
    for _ in range(2):  # writing again replaces the section
        write_probe_to_artifact(artifact, result, colours)
    assert (artifact / WEIGHTS_NAME).read_bytes() == weights
    encoder, config = load_encoder(artifact)
    assert config["weights_sha256"] == hashlib.sha256(weights).hexdigest()
    probe = config["probe"]
    assert probe["r2_mean"] == result.r2_mean and probe["random_r2_mean"] == result.random_r2_mean
    assert probe["dataset_fingerprint"] == colours.fingerprint and probe["dataset_task"] == "cartpole-swingup"
    assert probe["n_test_frames"] == result.n_test_frames and probe["r2"][3] is None
    text = (artifact / MODEL_CARD_NAME).read_text()
    # The card is rendered again from config.json, which now holds the probe: one section, the new numbers.
    assert text == card_text(config, str(artifact))
    assert text.count("## Probe") == 1 and "old numbers" not in text
    assert f"**{result.r2_mean:.3f}**" in text
    assert f"{result.r2_mean:.3f} vs {result.random_r2_mean:.3f}" in text


def test_write_probe_refuses_another_encoder(tmp_path, colours, colour_result):
    artifact = save_artifact(tmp_path / "enc", random_encoder_like(colour_encoder(), 5), SPEC)
    result = probe_encoder(artifact, colours, random_baseline=False, max_frames=20)
    other = save_artifact(tmp_path / "other", colour_encoder(), SPEC)
    config_before = (other / CONFIG_NAME).read_bytes()
    with pytest.raises(VPCPMError, match="weights sha256"):
        write_probe_to_artifact(other, result)
    assert (other / CONFIG_NAME).read_bytes() == config_before
    write_probe_to_artifact(artifact, result)  # no README yet: one is created
    assert "## Probe" in (artifact / MODEL_CARD_NAME).read_text()


def test_hub_specs_are_not_written(tmp_path, colour_result):
    with pytest.raises(VPCPMError, match="download"):
        write_probe_to_artifact("hub:org/encoder@main", colour_result)
    refused = CliRunner().invoke(probe_command, ["--encoder", "hub:org/encoder", "--data", str(tmp_path),
                                                 "--write-card"])
    assert refused.exit_code != 0 and "--write-card needs a local artifact" in refused.output


# ---------------------------------------------------------------------------------------------- CLI, real data
def test_cli_on_real_cartpole(tmp_path):
    data = collect_dataset("cartpole", "swingup", tmp_path / "cartpole", transitions=260, image_size=32,
                           render_profile="fast", progress=False)
    dataset = load_dataset(data)
    assert dataset.num_episodes == 3
    encoder = PixelEncoder((9, 28, 28), features_dim=8, n_filters=4, n_layers=2)
    artifact = save_artifact(tmp_path / "enc", encoder, dataset.pixel_spec)
    out = tmp_path / "probe.json"
    result = CliRunner().invoke(probe_command, ["--encoder", str(artifact), "--data", str(data), "--device", "cpu",
                                                "--write-card", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "| position[0] |" in result.output and "| velocity[1] |" in result.output
    assert "| **mean** |" in result.output
    record = json.loads(out.read_text())
    assert record["n_test_episodes"] == 1 and record["n_train_episodes"] == 2
    assert record["n_train_frames"] + record["n_test_frames"] == dataset.num_frames
    assert all(r is None or r <= 1.0 for r in record["r2"] + record["random_r2"])
    _, config = load_encoder(artifact)
    assert config["probe"]["r2"] == record["r2"] and config["probe"]["dataset_fingerprint"] == dataset.fingerprint
    assert ProbeResult.from_dict(record).to_dict() == record

    paper = save_artifact(tmp_path / "paper", encoder, {**dataset.pixel_spec, "render_profile": "paper"})
    refused = CliRunner().invoke(probe_command, ["--encoder", str(paper), "--data", str(data)])
    assert refused.exit_code != 0 and "render_profile='paper'" in refused.output
    assert "probe" not in json.loads((paper / CONFIG_NAME).read_text())


def test_a_run_is_probed_part_way_from_its_checkpoint(tmp_path):
    """`probe --encoder LOG_DIR` probes a run's latest checkpoint (its online encoder) while the run goes on: the
    same R^2 and weights sha256 as the artifact the run writes at that iteration, and the same data checks."""
    data = collect_dataset("cartpole", "swingup", tmp_path / "cartpole", transitions=130, image_size=48,
                           render_profile="fast", progress=False)
    log_dir = tmp_path / "enc.train"
    trainer = VPCPMPretrainer(data, "vpcpm", iterations=2, log_dir=log_dir, checkpoint_every=2, batch_size=8,
                              image_size=40, n_filters=8, progress=False, precision="fp32")
    trainer.train()
    artifact = trainer.save(tmp_path / "enc")
    encoder, record = load_checkpoint_encoder(log_dir / CHECKPOINT_NAME)
    assert record["iteration"] == 2 and not encoder.training
    expected = load_encoder(artifact)[0].state_dict()
    assert all(th.equal(v, expected[k]) for k, v in encoder.state_dict().items())

    args = ["--data", str(data), "--device", "cpu", "--precision", "fp32", "--no-random"]
    runs = {name: CliRunner().invoke(probe_command, ["--encoder", str(path), *args, "--json", f"{tmp_path / name}"])
            for name, path in (("log", log_dir), ("json", log_dir / CHECKPOINT_NAME), ("artifact", artifact))}
    assert all(run.exit_code == 0 for run in runs.values()), [run.output for run in runs.values()]
    assert f"the online encoder of {log_dir} at iteration 2" in runs["log"].output
    on = {name: json.loads((tmp_path / name).read_text()) for name in runs}
    assert on["log"]["checkpoint_iteration"] == on["json"]["checkpoint_iteration"] == 2
    assert on["artifact"]["checkpoint_iteration"] is None
    for key in ("r2", "test_episodes", "encoder_sha256"):
        assert on["log"][key] == on["json"][key] == on["artifact"][key]

    paper = colour_dataset(tmp_path / "paper", image_size=48, frame_stack=3, render_profile="paper")
    with pytest.raises(VPCPMError, match="render_profile='paper'"):
        probe_encoder(log_dir, paper, random_baseline=False)
    refused = CliRunner().invoke(probe_command, ["--encoder", str(log_dir), *args, "--write-card"])
    assert refused.exit_code == 2 and "not a checkpoint" in refused.output
    tensors = next(log_dir.glob("checkpoint-*.safetensors"))
    raw = bytearray(tensors.read_bytes())
    raw[-1] ^= 0xFF
    tensors.write_bytes(bytes(raw))
    with pytest.raises(VPCPMError, match=r"does not match the sha256.*probe the copy"):
        load_checkpoint_encoder(log_dir)
    for name in (CHECKPOINT_NAME, tensors.name):
        (log_dir / name).unlink()  # a run before its first checkpoint: only its log files
    with pytest.raises(FileNotFoundError, match="No checkpoint"):
        probe_encoder(log_dir, data)
