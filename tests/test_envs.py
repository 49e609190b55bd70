import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_vpcpm
from sb3_vpcpm.envs import SUITE_TASKS, default_action_repeat, env_id, make_dmc_env, make_dmc_vec_env, parse_task
from sb3_vpcpm.errors import VPCPMError

SMALL = dict(image_size=40, render_profile="fast")


@pytest.mark.parametrize(("domain", "task"), sb3_vpcpm.PAPER_TASKS)
def test_check_env_both_checkers(domain, task):
    env = make_dmc_env(domain, task, seed=0, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
    assert env.observation_space == gym.spaces.Box(0, 255, (9, 40, 40), np.uint8)
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    env.close()


@pytest.mark.parametrize(
    ("domain", "task", "repeat"),
    [("cartpole", "swingup", 8), ("finger", "spin", 2), ("walker", "walk", 2), ("reacher", "easy", 4),
     ("cheetah", "run", 4), ("ball_in_cup", "catch", 4)],
)
def test_default_action_repeat_and_episode_length(domain, task, repeat):
    assert default_action_repeat(domain) == repeat
    if domain in ("finger", "walker"):  # 500-step episodes: keep the suite fast
        env = make_dmc_env(domain, task, seed=1, image_size=16, render_profile="fast", action_repeat=50)
        expected_steps = 1000 // 50
    else:
        env = make_dmc_env(domain, task, seed=1, image_size=16, render_profile="fast")
        expected_steps = 1000 // repeat
    env.reset()
    for step in range(1, expected_steps + 1):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        assert info["env_steps"] == step * env.unwrapped.pixel_spec.action_repeat
        if step < expected_steps:
            assert not truncated
    assert truncated and info["env_steps"] == 1000
    env.close()


def test_reward_is_summed_over_repeats():
    repeated = make_dmc_env("cartpole", "swingup", seed=3, action_repeat=4, **SMALL)
    single = make_dmc_env("cartpole", "swingup", seed=3, action_repeat=1, **SMALL)
    repeated.reset(seed=3)
    single.reset(seed=3)
    action = np.array([0.7], dtype=np.float32)
    _, reward, _, _, info = repeated.step(action)
    total = sum(single.step(action)[1] for _ in range(4))
    assert reward == pytest.approx(total)
    assert info["env_steps"] == 4


def test_frame_stack_order_and_reset_fill():
    env = make_dmc_env("cartpole", "swingup", seed=0, frame_stack=3, action_repeat=1, **SMALL)
    obs, info = env.reset(seed=0)
    assert obs.shape == (9, 40, 40)
    np.testing.assert_array_equal(obs[0:3], obs[3:6])
    np.testing.assert_array_equal(obs[3:6], obs[6:9])
    first = obs[6:9].copy()
    frames = [first]
    for _ in range(3):
        obs, *_ = env.step(np.array([1.0], dtype=np.float32))
        frames.append(obs[6:9].copy())
    # newest last: after three steps the stack is frames 1, 2, 3
    np.testing.assert_array_equal(obs, np.concatenate(frames[1:4]))
    assert not np.array_equal(frames[0], frames[3]), "the cart moved; frames must differ"
    assert info["state"].dtype == np.float32 and info["state"].shape == (5,)


def test_render_returns_newest_frame():
    env = make_dmc_env("cartpole", "swingup", seed=0, render_mode="rgb_array", **SMALL)
    obs, _ = env.reset()
    obs, *_ = env.step(env.action_space.sample())
    frame = env.render()
    assert frame.shape == (40, 40, 3)
    np.testing.assert_array_equal(frame.transpose(2, 0, 1), obs[-3:])


def _rollout(env, seed, n=6):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    observations, rewards, states = [obs], [], [info["state"]]
    for _ in range(n):
        obs, reward, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        observations.append(obs)
        rewards.append(reward)
        states.append(info["state"])
    return np.stack(observations), np.array(rewards), np.stack(states)


@pytest.mark.parametrize("profile", ["fast", "paper"])
def test_seeding_is_deterministic(profile):
    a = make_dmc_env("reacher", "easy", image_size=32, render_profile=profile)
    b = make_dmc_env("reacher", "easy", image_size=32, render_profile=profile)
    first, second = _rollout(a, seed=7), _rollout(b, seed=7)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)
    other = _rollout(a, seed=8)
    assert not np.array_equal(first[2], other[2])


def test_constructor_seed_applies_to_first_reset():
    a = make_dmc_env("reacher", "easy", seed=5, **SMALL)
    b = make_dmc_env("reacher", "easy", seed=5, **SMALL)
    np.testing.assert_array_equal(a.reset()[1]["state"], b.reset()[1]["state"])


def test_profiles_render_differently_and_fast_is_recorded():
    fast = make_dmc_env("cartpole", "swingup", seed=0, image_size=48, render_profile="fast")
    paper = make_dmc_env("cartpole", "swingup", seed=0, image_size=48, render_profile="paper")
    assert fast.unwrapped.pixel_spec.render_profile == "fast"
    assert paper.unwrapped.pixel_spec.to_dict()["render_profile"] == "paper"
    assert not np.array_equal(fast.reset(seed=0)[0], paper.reset(seed=0)[0])


@pytest.mark.parametrize("profile", ["fast", "paper"])
@pytest.mark.parametrize(("domain", "task"), [("cartpole", "swingup"), ("walker", "walk")])
def test_frames_are_dm_control_s_own_render_bit_for_bit(domain, task, profile):
    """The env keeps one camera for every frame; each frame is what ``physics.render`` gives at that state, and
    stays so in the stack (the camera reuses its buffer: a frame is a copy), through steps, an episode's end and a
    reset."""
    env = make_dmc_env(domain, task, seed=0, image_size=40, render_profile=profile, action_repeat=100)
    pixel_env = env.unwrapped
    spec = pixel_env.pixel_spec

    def reference():
        return pixel_env._dmc.physics.render(height=40, width=40, camera_id=spec.camera_id,
                                             render_flag_overrides=dict(pixel_env._render_flags)).transpose(2, 0, 1)

    obs, _ = env.reset(seed=0)
    history = [reference()] * 3
    np.testing.assert_array_equal(obs, np.concatenate(history))
    camera = pixel_env._render_camera()
    for _ in range(12):  # 10 steps end the 1000-step episode at action repeat 100
        obs, _, _, truncated, _ = env.step(env.action_space.sample())
        history = [*history[1:], reference()]
        np.testing.assert_array_equal(obs, np.concatenate(history))  # the two older frames kept their pixels
        if truncated:
            obs, _ = env.reset()
            history = [reference()] * 3
            np.testing.assert_array_equal(obs, np.concatenate(history))
    assert pixel_env._render_camera() is camera, "one camera for all of them"
    env.close()
    assert pixel_env._camera is None


def test_gymnasium_make_by_id():
    env = gym.make("VPCPM/ball_in_cup-catch-v0", image_size=40, render_profile="fast")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 40, 40)
    assert env.unwrapped.pixel_spec.action_repeat == 4
    assert env.spec.kwargs["domain"] == "ball_in_cup"
    env.close()
    for domain, task in sb3_vpcpm.TRANSFER_TASKS:
        assert env_id(domain, task) in gym.registry


def test_registered_tasks_match_dm_control_suite():
    from dm_control import suite

    assert sorted(SUITE_TASKS) == sorted(suite.ALL_TASKS)


def test_parse_task():
    assert parse_task("ball_in_cup-catch") == ("ball_in_cup", "catch")
    assert parse_task("cartpole-swingup_sparse") == ("cartpole", "swingup_sparse")
    with pytest.raises(VPCPMError, match="cartpole-swingup"):
        parse_task("cartpole-fly")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(domain="cartpol", task="swingup"), "Valid domains:.*cartpole"),
        (dict(domain="cartpole", task="run"), "Valid tasks:.*swingup"),
        (dict(domain="cartpole", task="swingup", image_size=8), "image_size"),
        (dict(domain="cartpole", task="swingup", frame_stack=0), "frame_stack"),
        (dict(domain="cartpole", task="swingup", action_repeat=0), "action_repeat"),
        (dict(domain="cartpole", task="swingup", render_profile="pretty"), "paper"),
    ],
)
def test_bad_arguments(kwargs, match):
    domain, task = kwargs.pop("domain"), kwargs.pop("task")
    with pytest.raises(VPCPMError, match=match):
        make_dmc_env(domain, task, **kwargs)


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_vec_env(vec_env_cls):
    venv = make_dmc_vec_env("cartpole", "swingup", n_envs=2, seed=0, vec_env_cls=vec_env_cls,
                            action_repeat=50, **SMALL)
    obs = venv.reset()
    assert obs.shape == (2, 9, 40, 40) and obs.dtype == np.uint8
    assert not np.array_equal(obs[0], obs[1]), "envs are seeded seed + i"
    dones = np.zeros(2, bool)
    for _ in range(1000 // 50):
        obs, rewards, dones, infos = venv.step(np.zeros((2, 1), np.float32))
    assert dones.all()
    assert all(info["TimeLimit.truncated"] for info in infos), "SB3 must see truncation to bootstrap"
    assert venv.get_attr("pixel_spec")[0].image_size == 40
    venv.close()


def test_gl_backend_selection(monkeypatch):
    from sb3_vpcpm import envs

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(envs.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RuntimeError, match="libosmesa6"):
        envs.select_gl_backend()
    monkeypatch.setattr(envs.ctypes.util, "find_library", lambda name: "libOSMesa.so" if name == "OSMesa" else None)
    envs.select_gl_backend()
    import os

    assert os.environ["MUJOCO_GL"] == "osmesa"


def test_check_env_writes_its_frames_into_a_new_folder(tmp_path):
    from click.testing import CliRunner

    from sb3_vpcpm.cli import main

    out = tmp_path / "new" / "frames.png"  # its folder does not exist yet: it used to fail after the steps
    result = CliRunner().invoke(main, ["check-env", "--steps", "3", "--image-size", "32", "--out", str(out)])
    assert result.exit_code == 0 and f"wrote {out}" in result.output, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
