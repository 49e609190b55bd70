import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from sb3_vpcpm import RAD, make_dmc_vec_env, vpcpm_policy_kwargs
from sb3_vpcpm.callbacks import PaperEvalCallback, action_repeat_of, read_eval_csv
from sb3_vpcpm.cli import main
from sb3_vpcpm.errors import InvalidArgumentError, VPCPMError
from sb3_vpcpm.training import train_agent

SMALL = dict(batch_size=8, buffer_size=500, learning_starts=20)
SMALL_POLICY = dict(net_arch=[16], features_extractor_kwargs={"n_filters": 4, "n_layers": 2})


def test_eval_callback_counts_environment_steps(tmp_path):
    # action repeat 8: 10k env steps = 1250 agent steps; use eval_freq=200 env steps = 25 agent steps
    env = make_dmc_vec_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8)
    eval_env = make_dmc_vec_env("cartpole", "swingup", seed=99, image_size=24, render_profile="fast",
                                action_repeat=100)
    assert action_repeat_of(env) == 8
    model = RAD("RADSACPolicy", env, crop_size=16, seed=0, learning_starts=1000,
                policy_kwargs=vpcpm_policy_kwargs(None, net_arch=[16], features_dim=8,
                                                  features_extractor_kwargs={"image_size": 16, "n_filters": 4,
                                                                             "n_layers": 2}))
    callback = PaperEvalCallback(eval_env, tmp_path / "eval.csv", eval_freq=200, n_eval_episodes=2)
    model.learn(60, callback=callback)
    rows = read_eval_csv(tmp_path / "eval.csv")
    assert [r["env_steps"] for r in rows] == [0, 200, 400]
    assert [r["agent_steps"] for r in rows] == [0, 25, 50]
    assert all(len(r["returns"]) == 2 for r in rows)
    # resuming at 60 agent steps (480 env steps) keeps the rows before it and goes on from there
    model.learn(40, callback=PaperEvalCallback(eval_env, tmp_path / "eval.csv", eval_freq=200, n_eval_episodes=2),
                reset_num_timesteps=False)
    assert [r["env_steps"] for r in read_eval_csv(tmp_path / "eval.csv")] == [0, 200, 400, 600, 800]


def test_train_resume_and_report(tmp_path):
    out = tmp_path / "run"
    common = dict(task="cartpole-swingup", algo="drq", encoder=None, mode="finetune", seed=0, out=out,
                  eval_freq=400, eval_episodes=1, checkpoint_every=400, render_profile="fast", progress_bar=False,
                  algo_overrides=SMALL, policy_overrides=SMALL_POLICY)
    model = train_agent(env_steps=400, keep_buffer=True, **common)
    assert model.num_timesteps == 50
    for name in ("run.json", "eval.csv", "results.md", "curves.png", "agent/policy.safetensors",
                 "checkpoint/policy.safetensors", "checkpoint/replay_buffer.safetensors"):
        assert (out / name).exists(), name
    assert not list(out.rglob("*.pkl"))
    meta = json.loads((out / "run.json").read_text())
    assert meta["pixel_spec"]["action_repeat"] == 8 and meta["pixel_spec"]["image_size"] == 84
    # the report of the run gives its wall time (it was built before run.json recorded it, and said "–")
    row = next(line for line in (out / "results.md").read_text().splitlines() if line.startswith("| `"))
    assert row.rstrip(" |").endswith("min"), row
    with pytest.raises(FileExistsError, match="--resume"):
        train_agent(env_steps=800, **common)
    with pytest.raises(VPCPMError, match="--extend"):
        train_agent(env_steps=800, resume=True, **common)
    resumed = train_agent(env_steps=800, resume=True, extend=True, **common)
    assert resumed.num_timesteps == 100
    assert resumed.replay_buffer.size() >= 90, "the replay buffer came back with the checkpoint"
    assert [r["env_steps"] for r in read_eval_csv(out / "eval.csv")] == [0, 400, 800]


def test_cli_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["train", "--task", "cartpole-fly", "--out", str(tmp_path / "r")])
    assert result.exit_code != 0 and "Valid tasks" in result.output
    result = runner.invoke(main, ["train", "--task", "cartpole-swingup", "--algo", "ppo", "--out", str(tmp_path)])
    assert result.exit_code != 0 and "'rad', 'drq'" in result.output
    result = runner.invoke(main, ["train", "--task", "cartpole-swingup", "--encoder", str(tmp_path / "missing"),
                                  "--out", str(tmp_path / "r")])
    assert result.exit_code != 0 and "missing" in result.output
    assert not (tmp_path / "r").exists(), "nothing is created for a run that cannot start"
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "run.json").write_text("{}")
    result = runner.invoke(main, ["train", "--task", "cartpole-swingup", "--out", str(tmp_path / "taken")])
    assert result.exit_code != 0 and "is not a run folder of sb3-vpcpm train" in result.output
    assert (tmp_path / "taken" / "run.json").read_text() == "{}"
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text('{"format": "sb3_vpcpm-run"}')
    result = runner.invoke(main, ["train", "--task", "cartpole-swingup", "--out", str(tmp_path / "run")])
    assert result.exit_code != 0 and "Pass --resume to continue it, --overwrite to replace it" in result.output
    result = runner.invoke(main, ["evaluate", str(tmp_path / "taken")])
    assert result.exit_code != 0 and "not a run folder" in result.output


def test_evaluate_cli_and_video(tmp_path):
    out = tmp_path / "run"
    train_agent("cartpole-swingup", "rad", None, "frozen", env_steps=240, out=out, eval_freq=10_000,
                eval_episodes=1, render_profile="fast", progress_bar=False, algo_overrides=SMALL,
                policy_overrides=SMALL_POLICY)
    result = CliRunner().invoke(main, ["evaluate", str(out), "--episodes", "1", "--video", str(tmp_path / "v.gif")])
    assert result.exit_code == 0, result.output
    assert "1 episodes" in result.output and (tmp_path / "v.gif").stat().st_size > 0
    import imageio.v2 as imageio
    from PIL import Image

    from sb3_vpcpm.training import evaluate_agent, load_trained

    assert imageio.mimread(tmp_path / "v.gif")[0].shape[:2] == (256, 256 + 100)  # 100-px frames, RAD's renders
    model, spec = load_trained(out)
    returns, watchable = evaluate_agent(model, spec, 1, record=True)
    again, own = evaluate_agent(model, spec, 1, record=True, video_size=None)
    size = spec["image_size"]
    assert returns == again and own.shape == (len(watchable), size, size, 3) and len(own) > 5
    assert (watchable[:, :size, 256:] == own).all()  # the agent's frames, top right
    # beside them, the episode rendered again from its actions on a fresh env of the same seed: the same physics,
    # step for step, so that rendered at the agent's own size it is the agent's frames exactly
    from sb3_vpcpm.training import _evaluation_env, episode_video

    env, frames, actions = _evaluation_env(spec, 12345), [], []
    obs, done = env.reset(), False
    while not done and len(frames) < 30:
        action, _ = model.predict(obs, deterministic=True)
        frames.append(obs[0, -3:].transpose(1, 2, 0))
        actions.append(action[0].tolist())
        obs, _, dones, _ = env.step(action)
        done = bool(dones[0])
    env.close()
    frames = np.stack(frames)
    replay = episode_video(spec, actions, frames, 12345, size)
    assert (replay[:, :, :size] == frames).all() and (replay[:, :, size:] == frames).all()
    late = episode_video(spec, [actions[0], *actions[:-1]], frames, 12345, size)  # one step late
    assert not (late[:, :, :size] == frames).all()
    for step in (0, len(own) // 2, len(own) - 1):  # and at 256 px the same picture
        view = np.asarray(Image.fromarray(watchable[step, :, :256]).resize((size, size), Image.BILINEAR), float)
        assert np.corrcoef(view.ravel(), own[step].astype(float).ravel())[0, 1] > 0.9
    with pytest.raises(InvalidArgumentError, match="video_size"):
        evaluate_agent(model, spec, 1, record=True, video_size=8)


def test_a_long_episode_plays_in_real_time_in_at_most_max_video_frames():
    from sb3_vpcpm.training import MAX_VIDEO_FRAMES, playable

    frames = np.zeros((500, 4, 4, 3), dtype=np.uint8)
    kept, fps = playable(frames, {"action_repeat": 2})  # walker: 500 agent steps at 25 per second
    assert len(kept) == MAX_VIDEO_FRAMES and fps == 12
    kept, fps = playable(frames[:125], {"action_repeat": 8})
    assert len(kept) == 125 and fps == 6


def test_zoo_config_runs(tmp_path):
    cmd = [sys.executable, "-m", "sb3_vpcpm.cli", "zoo", "--algo", "rad", "--env", "VPCPM/cartpole-swingup-v0",
           "--gym-packages", "sb3_vpcpm", "-conf", "zoo_configs/rad_scratch.py", "-n", "40", "--log-folder",
           str(tmp_path), "--eval-freq", "-1", "--seed", "0",
           "--env-kwargs", "image_size:100", "render_profile:'fast'",
           "-params", "learning_starts:20", "batch_size:8", "buffer_size:300",
           "policy_kwargs:dict(net_arch=[16],features_extractor_kwargs=dict(image_size=84,n_filters=4,n_layers=2))"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    assert list(tmp_path.rglob("VPCPM-cartpole-swingup-v0.zip")), "the zoo saved the trained agent"


def test_zoo_without_a_config_says_which_to_pass():
    result = CliRunner().invoke(main, ["zoo", "--algo", "drq", "--env", "VPCPM/cartpole-swingup-v0"])
    assert result.exit_code == 1 and "pass -conf zoo_configs/drq_scratch.py" in result.output, result.output


def test_scratch_means_fine_tuned_and_a_frozen_random_encoder_is_a_labelled_control():
    import inspect

    from sb3_vpcpm.cli.agents import train_command
    from sb3_vpcpm.training import default_label

    assert inspect.signature(train_agent).parameters["mode"].default == "finetune"
    assert next(p for p in train_command.params if p.name == "mode").default == "finetune"
    assert default_label("rad", "finetune", None) == "RAD finetune scratch"
    assert default_label("drq", "frozen", None) == "DRQ frozen random (control)"
    assert default_label("rad", "frozen", "models/cartpole-swingup") == "RAD frozen cartpole-swingup"


def test_a_frozen_cached_checkpoint_is_the_model_and_resumes(tmp_path):
    """The last checkpoint of a frozen, feature-cached run holds the model as it ended: weights, every optimizer
    state, the replay buffer with its cached features; one update from it is the one the run would have made, and
    the run extends from it on those features."""
    import numpy as np
    import torch as th
    from stable_baselines3.common.logger import configure

    from sb3_vpcpm.agents import load_agent
    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder

    spec = dict(domain="cartpole", task="swingup", image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
                render_profile="fast")
    th.manual_seed(0)
    encoder = save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2), tmp_path / "enc",
                           {"pixel_spec": spec, "objective": "vpcpm"})
    out = tmp_path / "run"
    common = dict(task="cartpole-swingup", algo="rad", encoder=str(encoder), mode="frozen", seed=0, out=out,
                  eval_freq=10_000, eval_episodes=1, render_profile="fast", progress_bar=False, keep_buffer=True,
                  algo_overrides={**SMALL, "image_size": 48, "crop_size": 40}, policy_overrides={"net_arch": [16]})
    model = train_agent(env_steps=400, **common)
    assert model.cache_features
    loaded = load_agent(out / "checkpoint", replay_buffer=True)
    assert (loaded.num_timesteps, loaded._n_updates) == (model.num_timesteps, model._n_updates) == (50, 30)
    for key, value in model.policy.state_dict().items():
        assert th.equal(loaded.policy.state_dict()[key], value), key
    for name, saved, restored in ((name, *(optimizer(agent).state_dict() for agent in (model, loaded)))
                                   for name, optimizer in (("actor", lambda m: m.actor.optimizer),
                                                           ("critic", lambda m: m.critic.optimizer),
                                                           ("ent_coef", lambda m: m.ent_coef_optimizer))):
        assert saved["state"].keys() == restored["state"].keys() and saved["state"], name
        for index, state in saved["state"].items():
            assert state.keys() == restored["state"][index].keys(), name
            for key, value in state.items():  # Adam's step and both moments
                assert th.equal(th.as_tensor(restored["state"][index][key]), th.as_tensor(value)), (name, key)
    assert th.equal(loaded.log_ent_coef, model.log_ent_coef)
    arrays, restored = model.replay_buffer.state_arrays(), loaded.replay_buffer.state_arrays()
    assert arrays.keys() == restored.keys() and "conv_maps" not in arrays  # computed again from the frames
    for key, value in arrays.items():
        np.testing.assert_array_equal(restored[key], value, err_msg=key)
    maps = model.replay_buffer.conv_maps[:50].float()
    assert maps.abs().sum() > 0, "the cache holds conv maps, not zeros"
    # bf16 maps of fp32 convs computed in other batches: equal to bf16 rounding
    th.testing.assert_close(loaded.replay_buffer.conv_maps[:50].float(), maps, rtol=2 ** -7, atol=1e-5)
    # two updates from each (the critic's, then the critic's, actor's and temperature's), on one batch at one RNG
    # state; the learning rates are constant, so the progress SB3 sets in learn() does not matter
    steps = []
    for agent in (model, loaded):
        agent.set_logger(configure(None, []))
        agent.replay_buffer._draw = lambda batch_size: (np.arange(10, 18), np.zeros(8, dtype=np.int64))
        th.manual_seed(1)
        np.random.seed(1)  # noqa: NPY002 (the cached views are drawn with numpy's global RNG)
        agent.train(gradient_steps=2, batch_size=8)
        steps.append({"log_ent_coef": agent.log_ent_coef.detach().clone(),
                      **{k: v.clone() for k, v in agent.policy.state_dict().items()}})
        assert agent._n_updates == 32
    for key, value in steps[0].items():
        th.testing.assert_close(steps[1][key], value, rtol=1e-4, atol=1e-5, msg=key)
    resumed = train_agent(env_steps=480, resume=True, extend=True, **common)
    assert resumed.num_timesteps == 60
    th.testing.assert_close(resumed.replay_buffer.conv_maps[:50].float(), maps, rtol=2 ** -7, atol=1e-5)
