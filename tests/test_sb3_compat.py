"""SB3's private API as sb3_vpcpm uses it (:mod:`sb3_vpcpm.sb3_compat`), pinned against the installed SB3: a release
that renames or changes one of them fails the test named after it."""

from __future__ import annotations

import inspect
import tempfile

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common import base_class, logger, utils
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.sac.policies import SACPolicy

from sb3_vpcpm import sb3_compat
from sb3_vpcpm.sb3_compat import INHERITED_PRIVATE, OVERRIDDEN_HOOKS

OBS = spaces.Box(-1, 1, (3,), np.float32)
ACT = spaces.Box(-1, 1, (1,), np.float32)


class _Tiny(gym.Env):
    """A 3-number observation, one action, episodes of 5 steps: what SB3's loop needs, nothing rendered."""

    observation_space, action_space = OBS, ACT

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self._t += 1
        return np.full(3, self._t / 5, np.float32), 0.0, False, self._t >= 5, {}


def _sac(env=None, quiet=True, **kwargs):
    """A tiny SAC; ``quiet``: with a logger that makes no folder in the temp dir."""
    kwargs = {"buffer_size": 100, "learning_starts": 10, "batch_size": 4, "policy_kwargs": {"net_arch": [8]},
              "device": "cpu", "seed": 0, **kwargs}
    model = SAC("MlpPolicy", _Tiny() if env is None else env, **kwargs)
    if quiet:
        model.set_logger(sb3_compat.folderless_logger())
    return model


# ------------------------------------------------------------------ building without an env
def test_init_setup_model_is_an_argument_of_sac():
    parameter = inspect.signature(SAC.__init__).parameters["_init_setup_model"]
    assert parameter.default is True
    assert "_init_setup_model=False" in inspect.getsource(BaseAlgorithm.load)  # SB3 builds its own loads so


def test_build_unset_builds_nothing_and_takes_the_given_spaces():
    model = sb3_compat.build_unset(SAC, "MlpPolicy", None, observation_space=OBS, action_space=ACT,
                                   target_entropy=-1.0, device="cpu")
    assert getattr(model, "policy", None) is None and getattr(model, "replay_buffer", None) is None
    assert (model.observation_space, model.action_space, model.n_envs) == (OBS, ACT, 1)


def test_setup_model_builds_the_policy_and_the_replay_buffer_for_those_spaces():
    model = sb3_compat.build_unset(SAC, "MlpPolicy", None, observation_space=OBS, action_space=ACT,
                                   target_entropy=-1.0, buffer_size=50, device="cpu")
    sb3_compat.setup_model(model)
    assert isinstance(model.policy, SACPolicy) and model.policy.observation_space == OBS
    assert model.actor is model.policy.actor and model.critic is model.policy.critic  # SAC's aliases
    assert model.replay_buffer.observation_space == OBS and model.replay_buffer.buffer_size == 50
    assert model.predict(np.zeros(3, np.float32))[0].shape == (1,)


def test_build_unset_with_an_env_takes_its_spaces():
    model = sb3_compat.build_unset(SAC, "MlpPolicy", _Tiny(), observation_space=None, action_space=None,
                                   device="cpu")
    assert (model.observation_space, model.action_space) == (OBS, ACT)


# ------------------------------------------------------------------ counters
def test_n_updates_is_what_sac_train_counts_and_logs():
    model = _sac(learning_starts=5)
    assert sb3_compat.counters(model)["n_updates"] == 0
    model.learn(12)  # one gradient step per collected step after learning_starts
    assert sb3_compat.counters(model)["n_updates"] == model._n_updates == 12 - 5
    model.train(gradient_steps=3, batch_size=4)
    assert model._n_updates == 10 and model.logger.name_to_value["train/n_updates"] == 10


def test_episode_num_is_what_the_rollouts_count_and_dump_logs_records():
    model = _sac()
    model.learn(16)  # three 5-step episodes
    assert sb3_compat.counters(model) == {"num_timesteps": 16, "n_updates": 6, "episode_num": 3}
    sb3_compat.set_counters(model, num_timesteps=16, n_updates=6, episode_num=41)
    written = []

    class Record(logger.KVWriter):
        def write(self, key_values, key_excluded, step=0):
            written.append(dict(key_values))

    model.set_logger(logger.Logger(folder=None, output_formats=[Record()]))
    model.dump_logs()
    assert written[-1]["time/episodes"] == 41


def test_set_counters_survive_a_learn_that_keeps_the_counters():
    model = _sac()
    sb3_compat.set_counters(model, num_timesteps=100, n_updates=7, episode_num=20)
    model.learn(5, reset_num_timesteps=False)
    assert sb3_compat.counters(model) == {"num_timesteps": 105, "n_updates": 12, "episode_num": 21}


# ------------------------------------------------------------------ policy names
def test_policy_aliases_is_the_class_dict_that_policy_names_resolve_in():
    assert isinstance(vars(SAC)["policy_aliases"], dict)
    assert "self.policy_aliases" in inspect.getsource(BaseAlgorithm._get_policy_from_name)


def test_register_policy_rebinds_a_copy_and_the_name_builds_the_policy():
    class Algo(SAC):
        pass

    class Policy(SACPolicy):
        pass

    sac_aliases = dict(SAC.policy_aliases)
    sb3_compat.register_policy(Algo, "TestPolicy", Policy)
    assert SAC.policy_aliases == sac_aliases, "SB3's own dict is left as it was"
    model = Algo("TestPolicy", _Tiny(), buffer_size=20, policy_kwargs={"net_arch": [8]}, device="cpu")
    assert type(model.policy) is Policy


def test_radsacpolicy_and_cnnpolicy_names():
    from stable_baselines3.sac.policies import CnnPolicy

    from sb3_vpcpm.algorithms import PixelSAC
    from sb3_vpcpm.policies import RADSACPolicy

    assert SAC.policy_aliases["RADSACPolicy"] is RADSACPolicy and SAC.policy_aliases["CnnPolicy"] is CnnPolicy
    # RAD and DrQ need the shared encoder: "CnnPolicy" names RADSACPolicy there, as documented
    assert PixelSAC.policy_aliases == {"RADSACPolicy": RADSACPolicy, "CnnPolicy": RADSACPolicy}


# ------------------------------------------------------------------ the logger
def _log_folders(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith("SB3-")]


def test_sb3_default_logger_makes_a_folder_in_the_temp_dir(tmp_path, monkeypatch):
    """Why :func:`~sb3_vpcpm.sb3_compat.no_log_folder` exists: without tensorboard_log, SB3's logger makes an empty
    SB3-<date> folder in the temp dir at every learn()."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    sb3_logger = utils.configure_logger(verbose=0, tensorboard_log=None)
    assert len(_log_folders(tmp_path)) == 1
    assert sb3_logger.output_formats == []
    assert "self._custom_logger" in inspect.getsource(base_class.BaseAlgorithm._setup_learn)


@pytest.mark.parametrize("verbose", [0, 1])
def test_folderless_logger_writes_what_sb3s_default_writes(verbose, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    ours, sb3s = sb3_compat.folderless_logger(verbose), utils.configure_logger(verbose=verbose)
    assert ours.dir is None
    assert [type(f) for f in ours.output_formats] == [type(f) for f in sb3s.output_formats]
    assert all(f.file is logger.sys.stdout for f in ours.output_formats)


def test_no_log_folder_leaves_sb3s_choice_for_the_next_learn(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = _sac(quiet=False)
    with sb3_compat.no_log_folder(model):
        model._setup_learn(10)
    assert model.logger.dir is None and not model._custom_logger
    own = logger.Logger(folder=None, output_formats=[])
    model.set_logger(own)
    with sb3_compat.no_log_folder(model):
        model._setup_learn(10)
    assert model.logger is own and model._custom_logger, "a logger set by the user stays"
    assert _log_folders(tmp_path) == []


# ------------------------------------------------------------------ gradient steps after a rollout
@pytest.mark.parametrize("gradient_steps", [2, -1])
@pytest.mark.parametrize("train_freq", [1, 3])
def test_gradient_steps_after_rollout_are_the_ones_learn_makes(gradient_steps, train_freq):
    predicted, made = [], []

    class Predict(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            predicted.append(sb3_compat.gradient_steps_after_rollout(self.model, self.locals,
                                                                     self.training_env.num_envs))

    model = _sac(learning_starts=4, gradient_steps=gradient_steps, train_freq=train_freq)
    real = model.train
    model.train = lambda gradient_steps, batch_size: made.append(gradient_steps) or real(gradient_steps, batch_size)
    model.learn(12, callback=Predict())
    assert [n for n in predicted if n] == made and made


# ------------------------------------------------------------------ hooks and inherited private names
@pytest.mark.parametrize(("sb3_class", "name"), [(cls, name) for cls, names in OVERRIDDEN_HOOKS.items()
                                                  for name in names], ids=lambda v: getattr(v, "__name__", v))
def test_overridden_hook_exists_in_sb3(sb3_class, name):
    assert callable(getattr(sb3_class, name, None)), f"SB3's {sb3_class.__name__} has no {name} to override"


def _instance_attributes(cls):
    if issubclass(cls, SAC):
        model = _sac()
        model._setup_learn(10)
        return vars(model)
    return {}


@pytest.mark.parametrize(("sb3_class", "name"), [(cls, name) for cls, names in INHERITED_PRIVATE.items()
                                                  for name in names], ids=lambda v: getattr(v, "__name__", v))
def test_inherited_private_name_exists_in_sb3(sb3_class, name):
    assert hasattr(sb3_class, name) or name in _instance_attributes(sb3_class), \
        f"SB3's {sb3_class.__name__} has no {name}"


def _package_subclasses():
    from sb3_vpcpm import agents, algorithms, buffers, callbacks, policies

    for module in (agents, algorithms, buffers, callbacks, policies):
        for value in vars(module).values():
            if isinstance(value, type) and value.__module__ == module.__name__ and \
                    value.__mro__[-2] is not value and any(c.__module__.startswith("stable_baselines3")
                                                           for c in value.__mro__):
                yield value


def test_every_sb3_private_method_overridden_is_listed():
    """A private method of a subclass that SB3's base also has is an override of SB3's private API: it must be in
    OVERRIDDEN_HOOKS (so that the test above pins it), or be renamed if the collision is an accident."""
    unlisted = []
    for cls in _package_subclasses():
        sb3_bases = [base for base in cls.__mro__ if base.__module__.startswith("stable_baselines3")]
        for name, value in vars(cls).items():
            if not name.startswith("_") or name.startswith("__") or not inspect.isroutine(value):
                continue
            owners = [base.__name__ for base in sb3_bases if name in vars(base)]
            if owners and not any(name in names and issubclass(cls, sb3_class)
                                  for sb3_class, names in OVERRIDDEN_HOOKS.items()):
                unlisted.append(f"{cls.__name__}.{name} (SB3's {owners[0]})")
    assert unlisted == []


# ------------------------------------------------------------------ no SB3-<date> folder in the temp dir
def test_models_of_this_package_leave_no_log_folder(tmp_path, monkeypatch):
    """Training, loading and converting an agent (RAD.learn, load_agent, to_stock_sac) leaves no SB3-<date>
    folder in the temp dir, as SB3's default logger would at each learn()."""
    from sb3_vpcpm import RAD, make_dmc_env, vpcpm_policy_kwargs
    from sb3_vpcpm.agents import load_agent, save_agent, to_stock_sac

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    env = make_dmc_env("cartpole", "swingup", image_size=24, render_profile="fast", action_repeat=8, seed=0)
    model = RAD("RADSACPolicy", env, buffer_size=100, learning_starts=5, batch_size=4, seed=0, crop_size=16,
                policy_kwargs=vpcpm_policy_kwargs(None, features_dim=8, net_arch=[8], features_extractor_kwargs={
                    "n_filters": 4, "n_layers": 2, "image_size": 16, "precision": "fp32"}))
    model.learn(8)
    save_agent(model, tmp_path / "agent")
    loaded = load_agent(tmp_path / "agent", env)
    loaded.learn(4, reset_num_timesteps=False)
    stock = to_stock_sac(loaded, env)
    stock.learn(2, reset_num_timesteps=False)
    assert _log_folders(temp) == []
    env.close()
