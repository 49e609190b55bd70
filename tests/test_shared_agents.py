"""Shared agents: a finished run exported as a pickle-free folder with its evaluation, curve, GIF and card; pushed
to a loopback fake hub and loaded, evaluated and downloaded back from it, with the encoder's hub rules."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import pytest
import torch as th
from click.testing import CliRunner
from huggingface_hub import ModelCard, constants

from sb3_vpcpm import hub as sb3_hub
from sb3_vpcpm.agent_format import CURVES_NAME, EPISODE_NAME, POLICY_NAME
from sb3_vpcpm.agents import load_agent, save_agent
from sb3_vpcpm.cli import main
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.hub import load_encoder, push_agent, resolve
from sb3_vpcpm.run_format import read_run_record
from sb3_vpcpm.serialization import sha256_file
from sb3_vpcpm.settings import VIDEO_SIZE
from sb3_vpcpm.training import evaluate_run, export_run

try:  # hub: the loopback fake hub fixture
    from conftest import tiny_run
    from test_hub import RecordingHfApi, hub, make_artifact
except ImportError:  # tests/ imported as a package
    from tests.conftest import tiny_run
    from tests.test_hub import RecordingHfApi, hub, make_artifact  # noqa: F401

REPO = "org/agent"
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory):
    return export_run(run, tmp_path_factory.mktemp("shared") / "agent", episodes=2, seed=7)


def _mode(path):
    return stat.S_IMODE(path.stat().st_mode)


def _umask():
    umask = os.umask(0)
    os.umask(umask)
    return umask


def test_an_exported_agent_lists_every_file_and_records_its_protocol(run, exported):
    config = json.loads((exported / "config.json").read_text())
    assert set(config["files"]) == {POLICY_NAME, CURVES_NAME, EPISODE_NAME}
    for name, digest in config["files"].items():
        assert sha256_file(exported / name) == digest, name
    assert sorted(p.name for p in exported.iterdir()) == sorted([*config["files"], "config.json", "README.md"])
    assert _mode(exported) == 0o777 & ~_umask(), "not the 0700 of the staging folder"
    assert (exported / EPISODE_NAME).read_bytes()[:6] == b"GIF89a"
    assert config["pixel_spec"]["image_size"] == 48 and config["pixel_spec"]["render_profile"] == "fast"
    assert config["training"]["seed"] == 3 and config["training"]["env_steps"] == 160
    assert config["training"]["wall_time_s"] > 0
    # what the run's "auto" precisions resolved to, from its record
    assert config["training"]["precision"] == read_run_record(run).precision
    evaluation = config["evaluation"]
    assert evaluation["episodes"] == 2 and evaluation["deterministic"] and evaluation["env_seed"] == 7
    assert [row["env_steps"] for row in config["curve"]] == [0, 80, 160]
    # the recorded evaluation is the protocol it names: the same seed gives the same returns again
    assert evaluate_run(exported, episodes=2, seed=7) == pytest.approx(evaluation["returns"])


def test_the_card_states_seed_steps_wall_time_and_protocol(exported):
    card = ModelCard((exported / "README.md").read_text())
    config = json.loads((exported / "config.json").read_text())
    assert card.data.library_name == "sb3-vpcpm"
    result = card.data.eval_results[0]
    assert result.dataset_name == "cartpole-swingup" and result.metric_type == "mean_reward"
    assert result.metric_value.startswith(f"{config['evaluation']['mean']:.2f}")
    text = card.text
    wall = config["training"]["wall_time_s"]
    assert f"{wall:.0f} s wall time" in text if wall < 60 else "min wall time" in text
    for fact in ("seed 3", "160 environment steps", "deterministic", "seeded with 7", "seeded with 10003",
                 f"encoder in {config['evaluation']['encoder_precision']}", "torch ",
                 "encoder in {encoder}, heads in {heads} |".format(**config["training"]["precision"]),
                 "projections end with their LayerNorm |",  # RAD's
                 f"![learning curve]({CURVES_NAME})", f"![one evaluation episode]({EPISODE_NAME})",
                 f'load_agent("{exported}")', config["files"][POLICY_NAME]):
        assert fact in text, fact


def test_the_card_compares_with_the_published_results_at_the_agents_steps(exported):
    from sb3_vpcpm.cards import agent_card_text

    config = json.loads((exported / "config.json").read_text())
    assert "Published results" not in agent_card_text(config, "x"), "the paper has no 160-step results"
    at_100k = {**config, "training": {**config["training"], "env_steps": 100_000}}
    assert ("Published results on cartpole-swingup at 100k environment steps, for comparison: Table 2 RAD 454 ± 155 "
            "(VPCPM paper, Table 2, 5 seeds: encoder learnt end to end); Table 2 RAD+VPCPM 798 ± 42 (VPCPM paper, "
            "Table 2, 5 seeds: VPCPM encoder, fine-tuned); state SAC 835 (CURL paper, Table 1: SAC on the true state, "
            "mean).") in agent_card_text(at_100k, "x")
    drq = agent_card_text({**at_100k, "algo": "drq"}, "x")
    assert "Table 2 DrQ 759 ± 92 (" in drq and "Table 2 DrQ+VPCPM 825 ± 40 (" in drq and "Table 2 RAD" not in drq


def test_an_exported_agent_loads_without_unpickling(exported, no_unpickling):
    model = load_agent(exported)
    assert model.num_timesteps == 20 and type(model).__name__ == "RAD"


def test_export_refuses_to_replace_a_folder_and_unfinished_runs(run, tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="overwrite"):
        export_run(run, tmp_path / "taken", episodes=1)
    with pytest.raises(FileExistsError, match="not an agent folder"):  # before the evaluations
        export_run(run, tmp_path / "taken", episodes=1, overwrite=True)
    assert (tmp_path / "taken" / "notes.txt").read_text() == "mine"
    unfinished = tmp_path / "unfinished"
    shutil.copytree(run, unfinished)
    shutil.rmtree(unfinished / "agent")
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume"):  # a run's record (run.json, eval.csv)
        export_run(unfinished, tmp_path / "out", episodes=1)
    (unfinished / "checkpoint").mkdir()  # a run stopped part way keeps its checkpoint
    with pytest.raises(FileNotFoundError, match="has not finished; --resume it"):
        export_run(unfinished, tmp_path / "out", episodes=1)


def test_a_wrong_device_or_video_name_is_refused_before_any_episode(run, exported, tmp_path, monkeypatch):
    import sb3_vpcpm.training as training

    def no_episodes(*args, **kwargs):
        raise AssertionError("an episode was run")

    monkeypatch.setattr(training, "evaluate_agent", no_episodes)
    with pytest.raises(VPCPMError, match=r"out\.avi: its name must end in \.gif or \.mp4"):
        evaluate_run(exported, episodes=1, video=str(tmp_path / "out.avi"))  # the returns used to be lost
    for target in (exported, run):
        with pytest.raises(VPCPMError, match="device='bogus' is not a torch device"):
            evaluate_run(target, episodes=1, device="bogus")
    with pytest.raises(VPCPMError, match="device='bogus' is not a torch device"):
        export_run(run, tmp_path / "out", episodes=1, device="bogus")
    with pytest.raises(VPCPMError, match=r"video_size \(--video-size\)"):
        export_run(run, tmp_path / "out", episodes=1, video_size=8)
    for args in (["evaluate", str(exported), "--device", "bogus"], ["evaluate", str(exported), "--video", "x.avi"],
                 ["export", str(run), "--out", str(tmp_path / "out"), "--device", "bogus"]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 1 and result.output.startswith("Error: ") and result.output.count("\n") == 1, (
            args, result.output)
    assert not (tmp_path / "out").exists()


def test_export_video_size_sets_the_gif_and_0_gives_the_agents_frames_alone(run, exported, tmp_path):
    from PIL import Image

    with Image.open(exported / EPISODE_NAME) as default:
        assert default.height == VIDEO_SIZE and default.width > VIDEO_SIZE, "the replayed view beside the agent's"
    result = CliRunner().invoke(main, ["export", str(run), "--out", str(tmp_path / "small"), "--episodes", "1",
                                       "--video-size", "0"])
    assert result.exit_code == 0, result.output
    side = json.loads((run / "run.json").read_text())["pixel_spec"]["image_size"]
    with Image.open(tmp_path / "small" / EPISODE_NAME) as small:
        assert small.size == (side, side)


def _push(hub, folder, monkeypatch, *args):
    with monkeypatch.context() as patch:  # only the push goes through the recording HfApi
        patch.setattr(sb3_hub, "HfApi", lambda **kwargs: RecordingHfApi(hub, **kwargs))
        return CliRunner().invoke(main, ["push", str(folder), "--repo", REPO, *args])


def test_push_then_load_evaluate_and_download_from_the_hub(hub, exported, tmp_path, monkeypatch):
    result = _push(hub, exported, monkeypatch)
    assert result.exit_code == 0, result.output
    commit = hub.repos[REPO]["refs"]["main"]
    spec = f"hub:{REPO}@{commit}"
    assert f'load_agent("{spec}")' in result.output
    card = (resolve(spec, kind="agent") / "README.md").read_text()
    assert f'load_agent("hub:{REPO}@main")' in card, "the hub card loads from the hub"
    local, remote = load_agent(exported), load_agent(spec)
    assert all(th.equal(a, b) for a, b in zip(local.policy.state_dict().values(), remote.policy.state_dict().values()))
    video = tmp_path / "episode.gif"
    result = CliRunner().invoke(main, ["evaluate", spec, "--episodes", "1", "--seed", "7", "--video", str(video)])
    assert result.exit_code == 0, result.output
    assert video.read_bytes()[:6] == b"GIF89a"
    evaluation = json.loads((exported / "config.json").read_text())["evaluation"]
    assert f"{evaluation['returns'][0]:.1f}" in result.output
    # offline from the warm cache, and copied into a folder of one's own
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    assert load_agent(spec).num_timesteps == local.num_timesteps
    result = CliRunner().invoke(main, ["download", spec, "--out", str(tmp_path / "copy")])
    assert result.exit_code == 0 and "agent" in result.output, result.output
    assert json.loads((tmp_path / "copy" / "config.json").read_text())["files"] == \
        json.loads((exported / "config.json").read_text())["files"]
    assert _mode(tmp_path / "copy") == 0o777 & ~_umask()


def test_agents_and_encoders_are_not_confused(hub, exported, tmp_path, monkeypatch):
    assert _push(hub, exported, monkeypatch).exit_code == 0
    commit = hub.repos[REPO]["refs"]["main"]
    with pytest.raises(VPCPMError, match="is an sb3_vpcpm agent, not an encoder: load it with load_agent"):
        load_encoder(f"hub:{REPO}@main")
    resolve(f"hub:{REPO}@main", kind="agent")  # now in the cache
    before = len(hub.requests)
    with pytest.raises(VPCPMError, match="is an sb3_vpcpm agent, not an encoder"):
        load_encoder(f"hub:{REPO}@{commit}")
    assert len(hub.requests) == before, "a pinned spec is told apart in the cache, without a network call"
    assert sb3_hub.artifact_kind(f"hub:{REPO}@{commit}") == "agent" and sb3_hub.artifact_kind(exported) == "agent"
    encoder = make_artifact(tmp_path / "encoder")
    hub.add_commit("org/enc", {p.name: p.read_bytes() for p in encoder.iterdir()})
    with pytest.raises(VPCPMError, match="is an sb3_vpcpm encoder, not an agent: load it with vpcpm_policy_kwargs"):
        load_agent("hub:org/enc@main")
    assert sb3_hub.artifact_kind("hub:org/enc@main") == "encoder"
    # --overwrite replaces an artifact with one of its kind only: an agent may reference the encoder it would delete
    agent_copy = sb3_hub.download(f"hub:{REPO}@main", tmp_path / "agent-copy")
    for spec, folder, holds in ((f"hub:{REPO}@main", encoder, "an encoder, not an agent"),
                                ("hub:org/enc@main", agent_copy, "an agent, not an encoder")):
        before = {p.name: p.read_bytes() for p in folder.iterdir()}
        with pytest.raises(FileExistsError, match=f"holds {holds}, so it is not replaced by {spec}"):
            sb3_hub.download(spec, folder, overwrite=True)
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no staging folder left behind"
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)  # offline, from the cache: still told apart
    with pytest.raises(VPCPMError, match="is an sb3_vpcpm encoder, not an agent"):
        load_agent("hub:org/enc@main")


def test_a_damaged_cached_file_is_evicted_and_downloaded_again(hub, exported, monkeypatch):
    assert _push(hub, exported, monkeypatch).exit_code == 0
    commit = hub.repos[REPO]["refs"]["main"]
    folder = resolve(f"hub:{REPO}@{commit}", kind="agent")
    gif = (folder / EPISODE_NAME).resolve()
    gif.write_bytes(b"GIF89a tampered")
    again = resolve(f"hub:{REPO}@{commit}", kind="agent")
    config = json.loads((again / "config.json").read_text())
    assert sha256_file(again / EPISODE_NAME) == config["files"][EPISODE_NAME]


def test_checkpoints_and_pickle_only_repos_are_refused(hub, exported, tmp_path, monkeypatch):
    model = load_agent(exported)
    checkpoint = save_agent(model, tmp_path / "checkpoint", optimizers=True)
    with pytest.raises(VPCPMError, match="sb3-vpcpm export"):
        push_agent(checkpoint, REPO, api=RecordingHfApi(hub))
    result = _push(hub, checkpoint, monkeypatch)
    assert result.exit_code != 0 and "sb3-vpcpm export" in result.output
    hub.add_commit("org/pickled", {"model.zip": b"PK\x03\x04", "config.json": b"{}"})
    before = len(hub.requests)
    with pytest.raises(VPCPMError, match="only pickled weights"):
        load_agent("hub:org/pickled@main")
    assert not [r for r in hub.requests[before:] if "/resolve/" in r.path], "nothing was downloaded"


def test_agents_with_oversized_files_are_refused_before_downloading(hub, exported, monkeypatch):
    assert _push(hub, exported, monkeypatch).exit_code == 0
    hub.reported_size[POLICY_NAME] = 1 << 31
    before = len(hub.requests)
    with pytest.raises(VPCPMError, match="more than the"):
        load_agent(f"hub:{REPO}@main")
    assert not [r for r in hub.requests[before:] if "/resolve/" in r.path]


def _same_mean_actions(agent, sac, image_size=48, tolerance=1e-5):
    from sb3_vpcpm.envs import make_dmc_vec_env

    env = make_dmc_vec_env("cartpole", "swingup", image_size=image_size, render_profile="fast", seed=0)
    obs = env.reset()
    for _ in range(5):
        expected, _ = agent.predict(obs, deterministic=True)
        action, _ = sac.predict(obs, deterministic=True)
        assert action == pytest.approx(expected, abs=tolerance)
        obs, *_ = env.step(action)
    env.close()


def test_a_stock_sac_from_a_shared_agent_acts_like_it_and_trains(exported):
    from stable_baselines3 import SAC

    from sb3_vpcpm.envs import make_dmc_vec_env

    rad = load_agent(exported)
    sac = load_agent(exported, stock_sac=True)
    assert type(sac) is SAC and sac.num_timesteps == rad.num_timesteps
    assert float(sac.log_ent_coef.detach().exp()) == pytest.approx(float(rad.log_ent_coef.detach().exp()), rel=1e-5)
    group = sac.ent_coef_optimizer.param_groups[0]
    assert group["lr"] == rad.settings.ent_coef_lr and group["betas"] == tuple(rad.settings.ent_coef_betas)
    assert sac.replay_buffer.buffer_size == rad.settings.buffer_size, "it trains given an env, now or by set_env"
    _same_mean_actions(rad, sac)
    env = make_dmc_vec_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=0)
    with pytest.warns(UserWarning, match="clamps the log-std"):
        trained = load_agent(exported, env, stock_sac=True)
    assert trained.learning_starts == rad.num_timesteps + rad.settings.learning_starts, "no update on an empty buffer"
    trained.learn(40, reset_num_timesteps=False)
    assert trained._n_updates > rad._n_updates
    with pytest.raises(VPCPMError, match="stock_sac=True starts SB3's own replay buffer"):
        load_agent(exported, env, stock_sac=True, replay_buffer=True)
    env.close()


@pytest.mark.parametrize("algo", ["rad", "drq"])
def test_a_stock_sac_from_agents_built_as_the_docs_show(algo, tmp_path):
    # RAD("CnnPolicy", env) leaves features_extractor_class out of policy_kwargs: SB3's CnnPolicy would build
    # NatureCNN from it
    from sb3_vpcpm import RAD, DrQ, make_dmc_env
    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder
    from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs

    size = 48 if algo == "rad" else 40
    spec = dict(domain="cartpole", task="swingup", image_size=size, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    encoder = save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2), tmp_path / "enc",
                           {"pixel_spec": spec, "training": {"augmentation": {
                               "name": "random_crop" if algo == "rad" else "random_shift", "size": 40}}})
    env = make_dmc_env("cartpole", "swingup", image_size=size, render_profile="fast")
    for kwargs in ({"net_arch": [16], "features_extractor_kwargs": {"n_filters": 4, "n_layers": 2}},
                   vpcpm_policy_kwargs(encoder, freeze=True, net_arch=[16])):
        cls, extra = (RAD, {"crop_size": 40}) if algo == "rad" else (DrQ, {})
        model = cls("CnnPolicy", env, buffer_size=300, policy_kwargs=kwargs, seed=0, **extra)
        folder = save_agent(model, tmp_path / f"agent-{len(kwargs)}", optimizers=False)
        _same_mean_actions(load_agent(folder), load_agent(folder, stock_sac=True), size)


def test_a_float16_export_halves_the_weights_and_acts_like_the_float32_agent(run, exported, tmp_path):
    result = CliRunner().invoke(main, ["export", str(run), "--out", str(tmp_path / "half"), "--episodes", "2",
                                       "--seed", "7", "--no-gif", "--weights-dtype", "float16"])
    assert result.exit_code == 0, result.output
    assert "with float16 weights" in result.output and "as trained" in result.output
    half = tmp_path / "half"
    config = json.loads((half / "config.json").read_text())
    assert config["weights_dtype"] == "float16"
    assert json.loads((exported / "config.json").read_text())["weights_dtype"] == "float32"
    assert (half / POLICY_NAME).stat().st_size < 0.55 * (exported / POLICY_NAME).stat().st_size
    # the float32 evaluation is the exported agent's own (same episodes, same env seed)
    assert config["evaluation_float32"]["returns"] == pytest.approx(
        json.loads((exported / "config.json").read_text())["evaluation"]["returns"])
    assert len(config["evaluation"]["returns"]) == 2
    card = (half / "README.md").read_text()
    assert "ship in float16" in card and "encoder, in float16" in card
    assert f"in float32: {config['evaluation_float32']['mean']:.1f} ±" in card
    agent, reference = load_agent(half), load_agent(exported)
    weights, original = agent.policy.state_dict(), reference.policy.state_dict()
    assert all(t.dtype == th.float32 for t in weights.values() if t.is_floating_point())
    assert not all(th.equal(weights[k], original[k]) for k in weights), "the weights were rounded"
    assert all(th.equal(weights[k], original[k].half().float()) for k in weights if weights[k].is_floating_point())
    _same_mean_actions(reference, agent, tolerance=1e-2)
    for name, dtype, message in (("mislabelled", "float32", "records weights_dtype float32"),
                                 ("unknown", "float64", "weights_dtype must be one of"),
                                 ("older", None, "records weights_dtype float32")):  # no key: float32
        folder = Path(shutil.copytree(half, tmp_path / name))
        _write_config(folder, lambda c, d=dtype: c.update(weights_dtype=d) if d else c.pop("weights_dtype"))
        with pytest.raises(VPCPMError, match=message):
            load_agent(folder)


def test_weights_dtypes_are_checked_before_any_work(run, exported, tmp_path, monkeypatch):
    older = Path(shutil.copytree(exported, tmp_path / "older"))  # written before weights_dtype existed
    _write_config(older, lambda c: c.pop("weights_dtype"))
    assert load_agent(older).num_timesteps == 20
    monkeypatch.setattr("sb3_vpcpm.training.evaluate_agent", lambda *a, **k: pytest.fail("evaluated first"))
    with pytest.raises(VPCPMError, match="weights_dtype must be one of"):
        export_run(run, tmp_path / "bad", weights_dtype="bfloat16")
    assert not (tmp_path / "bad").exists()
    model = load_agent(exported)
    with pytest.raises(VPCPMError, match="a folder that resumes training keeps float32"):
        save_agent(model, tmp_path / "checkpoint", weights_dtype="float16")
    with pytest.raises(VPCPMError, match=r"metadata may not set \['weights_dtype'\]"):
        save_agent(model, tmp_path / "relabelled", optimizers=False, metadata={"weights_dtype": "float32"})
    with th.no_grad():
        model.actor.mu.weight[0, 0] = 1e6  # beyond float16's range
    with pytest.raises(VPCPMError, match=r"actor\.mu\.weight is not finite in float16"):
        save_agent(model, tmp_path / "overflow", optimizers=False, weights_dtype="float16")


def _write_config(folder, edit):
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda c: c["extras"].update(tensorboard_log="/tmp/x"), "extras may have"),
    (lambda c: c["policy_kwargs"].update(net_arch=[8192] * 12), "describes a network of at least"),
    (lambda c: c["policy_kwargs"]["features_extractor_kwargs"].update(n_filters=512, features_dim=4096),
     "608,491,008 parameters, more than the 50,000,000"),
    (lambda c: c["policy_kwargs"]["features_extractor_kwargs"].update(n_filters=64, features_dim=1024),
     "describes a network of at least"),
    (lambda c: c["observation_space"].update(shape=[9, 4096, 4096]), "outside"),
    (lambda c: c["files"].update({"../escape": "0" * 64}), "plain file names"),
    (lambda c: c["files"].update({"README.md": "0" * 64}), "plain file names"),
])
def test_hostile_agent_configs_are_refused_before_building(exported, tmp_path, edit, message):
    folder = Path(shutil.copytree(exported, tmp_path / "hostile"))
    _write_config(folder, edit)
    with pytest.raises(VPCPMError, match=message):
        load_agent(folder)


def test_agent_files_that_leave_the_folder_are_refused(exported, tmp_path):
    folder = Path(shutil.copytree(exported, tmp_path / "linked"))
    (folder / POLICY_NAME).unlink()
    (folder / POLICY_NAME).symlink_to("/dev/zero")
    with pytest.raises(VPCPMError, match="outside the agent folder"):
        load_agent(folder)
    blobs = tmp_path / "blobs"  # a hub cache's links into ../../blobs are allowed only in a cache snapshot
    blobs.mkdir()
    shutil.copy(exported / POLICY_NAME, blobs / "policy")
    nested = tmp_path / "x" / "agent"
    shutil.copytree(exported, nested)
    (nested / POLICY_NAME).unlink()
    (nested / POLICY_NAME).symlink_to(blobs / "policy")
    with pytest.raises(VPCPMError, match="outside the agent folder"):
        load_agent(tmp_path / "x" / "agent")


def test_a_corrupt_cached_config_is_evicted_and_downloaded_again(hub, exported, monkeypatch):
    assert _push(hub, exported, monkeypatch).exit_code == 0
    commit = hub.repos[REPO]["refs"]["main"]
    folder = resolve(f"hub:{REPO}@{commit}", kind="agent")
    (folder / "config.json").resolve().write_bytes(b"{not json")
    assert load_agent(f"hub:{REPO}@{commit}").num_timesteps == 20


def test_shared_files_the_config_does_not_list_are_refused(hub, exported, tmp_path, monkeypatch):
    files = {name: (exported / name).read_bytes() for name in ("policy.safetensors", "README.md", CURVES_NAME)}
    config = json.loads((exported / "config.json").read_text())
    config["files"] = {POLICY_NAME: config["files"][POLICY_NAME]}  # the curve is there, unlisted
    files["config.json"] = json.dumps(config).encode()
    hub.add_commit(REPO, files)
    with pytest.raises(VPCPMError, match=r"does not list curves\.png, which the repo holds"):
        load_agent(f"hub:{REPO}@main")
    result = CliRunner().invoke(main, ["download", f"hub:{REPO}@main", "--out", str(tmp_path / "copy")])
    assert result.exit_code != 0 and not (tmp_path / "copy").exists()


def test_push_accepts_a_file_of_the_folder_and_refuses_specs_and_incomplete_agents(hub, run, exported, tmp_path,
                                                                                  monkeypatch):
    result = _push(hub, exported / "config.json", monkeypatch)
    assert result.exit_code == 0 and "load_agent" in result.output, result.output
    requests = len(hub.requests)
    result = _push(hub, "hub:org/agent@main", monkeypatch)
    assert result.exit_code != 0 and len(hub.requests) == requests, "a spec is refused without any request"
    folder = Path(shutil.copytree(exported, tmp_path / "no-spec"))
    _write_config(folder, lambda c: c.pop("pixel_spec"))
    with pytest.raises(VPCPMError, match="records no pixel_spec"):
        push_agent(folder, REPO, api=RecordingHfApi(hub))
    # a run's own agent/ folder is not an export (no evaluation); a config naming a local encoder path is refused
    with pytest.raises(VPCPMError, match="records no evaluation"):
        push_agent(run / "agent", REPO, api=RecordingHfApi(hub))
    folder = Path(shutil.copytree(exported, tmp_path / "local-path"))
    _write_config(folder, lambda c: c["policy_kwargs"].setdefault("features_extractor_kwargs", {}).update(
        encoder={"encoder_reference": {"source": str(tmp_path / "enc"), "sha256": "a" * 64}}))
    with pytest.raises(VPCPMError, match="local path"):
        push_agent(folder, REPO, api=RecordingHfApi(hub))
    assert len(hub.requests) == requests


def test_exported_configs_carry_no_local_paths():
    from sb3_vpcpm.agent_format import with_encoder_source

    kwargs = {"net_arch": [16], "features_extractor_kwargs": {
        "encoder": {"encoder_reference": {"source": "/home/me/models/cartpole-swingup", "sha256": "a" * 64}}}}
    portable = with_encoder_source(kwargs, "cartpole-swingup", keep_hub_specs=True)
    assert portable["features_extractor_kwargs"]["encoder"] == {
        "encoder_reference": {"source": "cartpole-swingup", "sha256": "a" * 64}}
    hub_kwargs = {"encoder": {"encoder_reference": {"source": "hub:org/enc@" + "b" * 40, "sha256": "a" * 64}}}
    assert with_encoder_source(hub_kwargs, "x", keep_hub_specs=True) == hub_kwargs, "a pinned hub spec is portable"


def test_an_agent_whose_kwargs_leave_the_architecture_to_its_encoder_loads(tmp_path):
    # RAD("CnnPolicy", env, policy_kwargs={"features_extractor_kwargs": {"encoder": PATH}}) takes the encoder's
    # 4 filters and 2 layers from the artifact: the size check must not assume the paper's 32 x 4
    from sb3_vpcpm import RAD, make_dmc_env
    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder

    spec = dict(domain="cartpole", task="swingup", image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    encoder = save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2), tmp_path / "enc",
                           {"pixel_spec": spec, "training": {"augmentation": {"name": "random_crop", "size": 40}}})
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast")
    model = RAD("CnnPolicy", env, crop_size=40, buffer_size=300, seed=0,
                policy_kwargs={"net_arch": [16], "features_extractor_kwargs": {"encoder": str(encoder)}})
    folder = save_agent(model, tmp_path / "agent", optimizers=False)
    _same_mean_actions(model, load_agent(folder))


def test_an_evaluation_records_the_code_s_version_not_a_stale_install_s(exported, monkeypatch):
    # an editable install keeps the metadata of the version it was installed at (0.2.0 while the code said 0.2.1:
    # every agent exported on 2026-12-21 recorded 0.2.0 in its evaluation)
    import importlib.metadata

    from sb3_vpcpm.training import _versions
    from sb3_vpcpm.version import __version__

    config = json.loads((exported / "config.json").read_text())
    assert config["evaluation"]["versions"]["sb3-vpcpm"] == config["package_version"] == __version__
    assert f"sb3-vpcpm {__version__}," in (exported / "README.md").read_text()
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.0.1" if name == "sb3-vpcpm" else real(name))
    versions = _versions()
    assert versions["sb3-vpcpm"] == __version__ and versions["torch"] == real("torch")


def test_an_encoder_given_for_an_agent_is_named_as_one(tmp_path):
    encoder = Path(__file__).resolve().parents[1] / "models" / "cartpole-swingup"
    with pytest.raises(VPCPMError, match="is an encoder artifact, not an agent: train an agent on it"):
        evaluate_run(encoder, episodes=1)
    result = CliRunner().invoke(main, ["evaluate", str(encoder), "--episodes", "1"])
    assert result.exit_code == 1 and "sb3-vpcpm train --encoder" in result.output, result.output
    assert "save_agent" not in result.output  # it used to advise saving "the agent" again
