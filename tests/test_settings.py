"""The paper's settings (Table 1) are written once and every entry point gets the same values."""

from __future__ import annotations

import json

import pytest

from sb3_vpcpm import RAD, DrQ, make_dmc_env, paper_settings
from sb3_vpcpm.envs import PAPER_TASKS
from sb3_vpcpm.settings import AgentSettings
from sb3_vpcpm.training import _settings, train_agent
from sb3_vpcpm.zoo import zoo_hyperparams

ALGO_CLASSES = {"rad": RAD, "drq": DrQ}


@pytest.mark.parametrize("algo", ["rad", "drq"])
@pytest.mark.parametrize(("domain", "task"), PAPER_TASKS)
def test_python_api_gets_what_train_gets(domain, task, algo):
    train_settings, _, _ = _settings(domain, algo, {}, {})
    env = make_dmc_env(domain, task, render_profile="fast", **train_settings.env_kwargs())
    try:
        model = ALGO_CLASSES[algo]("CnnPolicy", env, _init_setup_model=False)
    finally:
        env.close()
    assert model.settings == train_settings == paper_settings(domain, algo)
    for name in ("learning_rate", "batch_size", "buffer_size", "learning_starts", "tau", "gamma",
                 "target_update_interval", "actor_update_interval", "n_target_augmentations", "n_q_augmentations",
                 "ent_coef", "ent_coef_lr", "augmentation", "crop_size", "pad"):
        assert getattr(model, name) == getattr(train_settings, name), name
    assert model.ent_coef_betas == train_settings.ent_coef_betas
    for name in ("encoder_tau", "log_std_bounds"):
        assert model.policy_kwargs[name] == getattr(train_settings, name), name
    assert model.policy_kwargs["net_arch"] == [1024, 1024]
    zoo = zoo_hyperparams(algo)[f"VPCPM/{domain}-{task}-v0"]
    assert {k: zoo[k] for k in train_settings.algo_kwargs()} == train_settings.algo_kwargs()
    assert {k: zoo["policy_kwargs"][k] for k in train_settings.policy_kwargs()} == train_settings.policy_kwargs()


def test_table_1():
    assert paper_settings("cheetah", "rad").learning_rate == 2e-4
    assert paper_settings("cheetah", "drq").learning_rate == 1e-3
    drq = paper_settings("walker", "drq")
    assert (drq.encoder_tau, drq.ent_coef_betas, drq.log_std_bounds) == (0.01, (0.9, 0.999), (-10.0, 2.0))
    assert (drq.n_target_augmentations, drq.n_q_augmentations, drq.image_size, drq.action_repeat) == (2, 2, 84, 2)
    rad = paper_settings("cartpole", "rad")
    assert (rad.encoder_tau, rad.ent_coef_betas, rad.image_size, rad.crop_size, rad.action_repeat) == (
        0.05, (0.5, 0.999), 100, 84, 8)
    with pytest.raises(TypeError, match="Unknown settings"):
        rad.replace(lerning_rate=1.0)
    assert AgentSettings.from_dict(json.loads(json.dumps(rad.to_dict()))) == rad


def test_the_attributes_users_read_where_they_were(tmp_path):
    env = make_dmc_env("cheetah", "run", image_size=84, render_profile="fast")
    small = dict(buffer_size=300, policy_kwargs=dict(net_arch=[16]))
    drq = DrQ("CnnPolicy", env, **small)
    assert drq.policy.encoder_tau == 0.01 and drq.policy.actor.log_std_bounds == (-10.0, 2.0)
    assert drq.ent_coef_optimizer.param_groups[0]["betas"] == (0.9, 0.999)
    assert drq.ent_coef_optimizer.param_groups[0]["lr"] == 1e-4 and drq.learning_rate == 1e-3
    rad = RAD("CnnPolicy", make_dmc_env("cheetah", "run", image_size=100, render_profile="fast"), **small)
    assert rad.learning_rate == 2e-4 and rad.policy.actor.log_std_bounds == (-10.0, 2.0)
    assert rad.ent_coef_optimizer.param_groups[0]["betas"] == (0.5, 0.999)
    # An explicit argument overrides the paper's value, and the settings say so.
    custom = RAD("CnnPolicy", make_dmc_env("cheetah", "run", image_size=100, render_profile="fast"),
                 learning_rate=5e-4, buffer_size=300, policy_kwargs=dict(net_arch=[16], encoder_tau=0.2))
    assert custom.learning_rate == 5e-4 and custom.policy.encoder_tau == 0.2
    assert custom.settings.learning_rate == 5e-4 and custom.settings.encoder_tau == 0.2
    assert custom.settings.net_arch == (16,)


def test_run_json_records_the_effective_settings(tmp_path):
    out = tmp_path / "run"
    model = train_agent("cartpole-swingup", "rad", None, "finetune", env_steps=16, out=out, eval_freq=10_000,
                        eval_episodes=1, render_profile="fast", progress_bar=False,
                        algo_overrides=dict(batch_size=8, buffer_size=300, learning_starts=1, learning_rate=3e-4),
                        policy_overrides=dict(net_arch=[16], features_extractor_kwargs={"n_filters": 4,
                                                                                         "n_layers": 2}))
    recorded = json.loads((out / "run.json").read_text())["settings"]
    expected = paper_settings("cartpole", "rad").replace(batch_size=8, buffer_size=300, learning_starts=1,
                                                         learning_rate=3e-4, net_arch=(16,))
    assert AgentSettings.from_dict(recorded) == expected == model.settings
