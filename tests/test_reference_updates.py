"""One update of RAD, DrQ (K = M = 2) and VPCPM against small reference updates written here from the papers'
equations (SAC, RAD, DrQ, VPCPM's Algorithm 1 and the authors' code), on the same weights, batch and
augmentation draws: losses and parameters agree within float tolerance.

The references use the networks' layers only (``nn.Linear`` stacks, the conv encoder), never the package's update
helpers, so a wrong detach, target, temperature loss, averaging or update cadence in the package shows up here.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch as th
import torch.nn.functional as F

from sb3_vpcpm import RAD, DrQ, make_dmc_env, vpcpm_policy_kwargs
from sb3_vpcpm.augmentations import crop_at, random_shift
from sb3_vpcpm.pretraining.trainer import VPCPMPretrainer

try:
    from conftest import random_dataset
except ImportError:  # tests/ imported as a package
    from tests.conftest import random_dataset

ATOL, RTOL = 2e-5, 1e-4


# ---------------------------------------------------------------------------------------------- RAD and DrQ
def squashed_gaussian(actor, features, noise):
    """SAC's tanh-Gaussian policy with RAD's log-std rescale into the bounds: action and log pi."""
    latent = actor.latent_pi(features)
    mean, log_std = actor.mu(latent), actor.log_std(latent)
    low, high = actor.log_std_bounds
    log_std = low + 0.5 * (high - low) * (th.tanh(log_std) + 1)
    pre_tanh = mean + noise * log_std.exp()
    action = th.tanh(pre_tanh)
    log_pi = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_pi = log_pi - th.log(1 - action.pow(2) + 1e-6).sum(-1)
    return action, log_pi.unsqueeze(-1)


def q_values(critic, features, actions):
    return [q(th.cat([features, actions], dim=1)) for q in critic.q_networks]


#: How each reference's encoder ends: RAD/CURL build actor and critic encoders with ``output_logits=True`` (the
#: LayerNorm's output; the VPCPM authors' RAD code too), DrQ with ``output_logits = False`` (tanh of it).
TANH = {"rad": False, "drq": True}


def project(head, conv, algo):
    """The references' ``fc -> ln [-> tanh]`` on flattened conv features, from the head's weights."""
    linear, norm = head[0], head[1]
    h = F.layer_norm(F.linear(conv, linear.weight, linear.bias), norm.normalized_shape, norm.weight, norm.bias)
    return th.tanh(h) if TANH[algo] else h


def encode(extractor, uint8, algo):
    return project(extractor.encoder.head, extractor.encoder.convs(uint8.float() / 255).flatten(1), algo)


def conv_features(critic_extractor, uint8):
    return critic_extractor.encoder.convs(uint8.float() / 255).flatten(1).detach()


def actor_encode(actor, critic_extractor, uint8, algo):
    """RAD/CURL's ``actor(obs, detach_encoder=True)``: the (tied) critic convs, detached, then the actor's own
    Linear and LayerNorm (and tanh for DrQ)."""
    return project(actor.features_extractor.head, conv_features(critic_extractor, uint8), algo)


def reference_update(policy, log_alpha, optimizers, data, obs_views, next_views, noises, settings, update, algo):
    """One update by the equations: the TD target averaged over K next views, the Q loss over M views, the
    actor and temperature every 2 updates (the actor's own projection of the first view's convs, detached; Q by the
    critic after its step, its encoder detached: ``critic(obs, pi, detach_encoder=True)``), then Polyak averaging."""
    critic, target, actor = policy.critic, policy.critic_target, policy.actor
    alpha = log_alpha.exp().detach()
    with th.no_grad():
        targets = []
        for view, noise in zip(next_views, noises[: len(next_views)]):
            next_action, next_log_pi = squashed_gaussian(
                actor, actor_encode(actor, critic.features_extractor, view, algo), noise)
            next_q = th.min(*q_values(target, encode(target.features_extractor, view, algo), next_action))
            targets.append(data.rewards + settings["gamma"] * (1 - data.dones) * (next_q - alpha * next_log_pi))
        y = th.stack(targets).mean(0)
    features = [encode(critic.features_extractor, view, algo) for view in obs_views]
    # the package's one documented departure (docs/paper.md, "One encoder pass"): the actor update reuses the critic
    # pass's conv output, from before the critic step, where RAD/CURL run the convs again
    convs = conv_features(critic.features_extractor, obs_views[0])
    # SAC's J_Q = E[1/2 (Q(s, a) - y)^2] per Q network, averaged over DrQ's M augmentations
    critic_loss = sum(0.5 * F.mse_loss(q, y) for f in features for q in q_values(critic, f, data.actions))
    critic_loss = critic_loss / len(obs_views)
    optimizers["critic"].zero_grad()
    critic_loss.backward()
    optimizers["critic"].step()
    losses = {"critic": critic_loss.item()}
    if update % 2 == 0:
        action, log_pi = squashed_gaussian(actor, project(actor.features_extractor.head, convs, algo),
                                           noises[len(next_views)])
        # the critic is not trained by the actor loss: evaluate Q with its current weights (its projection after its
        # step)
        with th.no_grad():
            critic_features = project(critic.features_extractor.encoder.head, convs, algo)
        q = th.min(*q_values(critic, critic_features, action))
        actor_loss = (alpha * log_pi - q).mean()
        optimizers["actor"].zero_grad()
        actor_loss.backward()
        optimizers["actor"].step()
        alpha_loss = (log_alpha.exp() * (-log_pi - settings["target_entropy"]).detach()).mean()  # RAD / DrQ
        optimizers["alpha"].zero_grad()
        alpha_loss.backward()
        optimizers["alpha"].step()
        losses.update(actor=actor_loss.item(), alpha=alpha_loss.item())
        with th.no_grad():
            for name, param in critic.named_parameters():
                tau = settings["encoder_tau"] if name.startswith("features_extractor.") else settings["tau"]
                target_param = dict(target.named_parameters())[name]
                target_param.mul_(1 - tau).add_(tau * param)
    return losses


@pytest.fixture(scope="module")
def env():
    env = make_dmc_env("cartpole", "swingup", image_size=28, render_profile="fast", seed=0)
    yield env
    env.close()


@pytest.mark.parametrize("algo", ["rad", "drq"])
def test_one_update_matches_the_equations(env, algo, monkeypatch):
    cls = {"rad": RAD, "drq": DrQ}[algo]
    extractor = {"n_filters": 4, "n_layers": 2, **({"image_size": 24} if algo == "rad" else {})}
    model = cls("CnnPolicy", env, buffer_size=300, learning_starts=10_000, batch_size=8, seed=0,
                encoder_precision="fp32", crop_size=24, device="cpu",
                policy_kwargs=vpcpm_policy_kwargs(None, features_dim=8, net_arch=[16],
                                                  features_extractor_kwargs=extractor))
    model.learn(40)  # fills the buffer, no update
    data = model.replay_buffer.sample(8)
    k, m = model.n_target_augmentations, model.n_q_augmentations
    assert (k, m) == ((1, 1) if algo == "rad" else (2, 2))
    gen = th.Generator().manual_seed(3)

    def draw(images):
        if algo == "rad":
            top, left = (th.randint(0, 5, (len(images),), generator=gen) for _ in range(2))
            return crop_at(images, top, left, 24)
        return random_shift(images, 4, generator=gen)

    settings = {"gamma": model.gamma, "tau": model.tau, "encoder_tau": model.policy.encoder_tau,
                "target_entropy": model.target_entropy}
    reference = copy.deepcopy(model.policy)
    reference.actor.features_extractor.__dict__["extractor"] = reference.critic.features_extractor
    log_alpha = model.log_ent_coef.detach().clone().requires_grad_(True)
    optimizers = {
        "critic": th.optim.Adam(reference.critic.parameters(), lr=model.learning_rate),
        "actor": th.optim.Adam(reference.actor.parameters(), lr=model.learning_rate),
        "alpha": th.optim.Adam([log_alpha], lr=model.ent_coef_lr, betas=model.ent_coef_betas),
    }
    for update in (1, 2):  # update 2 also steps the actor, the temperature and the targets
        # The same augmentation draws and policy noise for the package and the reference.
        next_views = [draw(data.next_observations) for _ in range(k)]
        obs_views = [draw(data.observations) for _ in range(m)]
        noises = [th.randn(8, 1, generator=gen) for _ in range(k + 1)]
        views, calls = iter(next_views + obs_views), iter(noises)
        monkeypatch.setattr(model, "_augment", lambda _, views=views: next(views))
        monkeypatch.setattr(th.distributions.normal, "_standard_normal",
                            lambda shape, dtype, device, calls=calls: next(calls))
        model.replay_buffer.sample = lambda *args, **kwargs: data
        model.train(gradient_steps=1, batch_size=8)
        monkeypatch.undo()
        expected = reference_update(reference, log_alpha, optimizers, data, obs_views, next_views, noises, settings,
                                    update, algo)
        logged = model.logger.name_to_value
        assert logged["train/critic_loss"] == pytest.approx(expected["critic"], rel=RTOL, abs=ATOL)
        if update == 2:
            assert logged["train/actor_loss"] == pytest.approx(expected["actor"], rel=RTOL, abs=ATOL)
            assert logged["train/ent_coef_loss"] == pytest.approx(expected["alpha"], rel=RTOL, abs=ATOL)
        for name, module in (("critic", "critic"), ("actor", "actor"), ("critic_target", "critic_target")):
            ours = dict(getattr(model.policy, module).named_parameters())
            theirs = dict(getattr(reference, module).named_parameters())
            assert ours.keys() == theirs.keys()
            for key in ours:
                th.testing.assert_close(ours[key], theirs[key], atol=ATOL, rtol=RTOL, msg=f"{name}.{key}")
        th.testing.assert_close(model.log_ent_coef.detach(), log_alpha.detach(), atol=ATOL, rtol=RTOL)
    assert not th.equal(model.log_ent_coef.detach(), th.log(th.tensor([0.1]))), "the temperature did move"


# ---------------------------------------------------------------------------------------------- VPCPM
def reference_vpcpm_iteration(nets, optimizers, batch, iteration, tau):
    """Algorithm 1 with the authors' code: EMA of the target encoder every 2 iterations (before the steps), the
    contrastive forward step (encoder + action encoder + F + W), then the L1 inverse step (encoder + I)."""
    if iteration % 2 == 0:
        with th.no_grad():
            for online, target in zip(nets["encoder"].parameters(), nets["target"].parameters()):
                target.mul_(1 - tau).add_(tau * online)
    z_t = nets["encoder"](batch["obs"])
    z_hat = nets["forward"](th.cat([z_t, nets["action"](batch["actions"])], dim=1))
    with th.no_grad():
        z_bar = nets["target"](batch["next_obs"])
    logits = z_hat @ (nets["W"] @ z_bar.T)
    logits = logits - logits.max(dim=1, keepdim=True).values
    forward_loss = F.cross_entropy(logits, th.arange(len(logits)))
    optimizers["forward"].zero_grad()
    forward_loss.backward()
    optimizers["forward"].step()
    predicted = nets["inverse"](th.cat([nets["encoder"](batch["obs"]), nets["encoder"](batch["next_obs"])], dim=1))
    inverse_loss = (predicted - batch["actions"]).abs().mean()
    optimizers["inverse"].zero_grad()
    inverse_loss.backward()
    optimizers["inverse"].step()
    return forward_loss.item(), inverse_loss.item()


@pytest.mark.parametrize("output_activation", [None, "tanh"])
def test_vpcpm_iterations_match_the_authors_update(tmp_path, output_activation):
    data = random_dataset(tmp_path / "data", image_size=32, length=29)
    trainer = VPCPMPretrainer(data, "vpcpm", iterations=3, batch_size=16, image_size=28, n_filters=4, n_layers=2,
                              features_dim=8, precision="fp32", channels_last=False, prefetch=0, progress=False,
                              output_activation=output_activation,
                              objective_kwargs={"inverse_hidden_dims": [32], "encoder_tau": 0.2})
    # the authors pretrain inside their RAD agent, whose encoder ends with its LayerNorm (output_logits=True)
    assert trainer.encoder.output_activation == (output_activation or "none")
    # Adam's first step is lr * g / (|g| + eps): a gradient entry near eps moves by a rounding-sized share of lr, so
    # weights are compared to a tenth of one step (a wrong update moves them by whole steps)
    param_atol = max(ATOL, 0.1 * trainer.lr)
    objective = trainer.objective
    reference = copy.deepcopy(objective)
    nets = {"encoder": reference.encoder, "target": reference.target_encoder, "action": reference.action_encoder,
            "forward": reference.forward_model, "W": reference.similarity.W, "inverse": reference.inverse_model}
    forward_params = [*reference.encoder.parameters(), *reference.action_encoder.parameters(),
                      *reference.forward_model.parameters(), reference.similarity.W]
    optimizers = {"forward": th.optim.Adam(forward_params, lr=trainer.lr),
                  "inverse": th.optim.Adam([*reference.encoder.parameters(), *reference.inverse_model.parameters()],
                                           lr=trainer.lr)}
    for iteration in range(3):
        batch = trainer._prepare_batch(iteration)
        expected = reference_vpcpm_iteration(nets, optimizers, batch, iteration, tau=0.2)
        metrics = trainer.train_step(batch)
        trainer.iteration += 1
        assert metrics["loss/forward"] == pytest.approx(expected[0], rel=RTOL, abs=ATOL)
        assert metrics["loss/inverse"] == pytest.approx(expected[1], rel=RTOL, abs=ATOL)
        ours, theirs = objective.state_dict(), reference.state_dict()
        for key in ours:
            th.testing.assert_close(ours[key], theirs[key], atol=param_atol, rtol=RTOL, msg=key)
    # the EMA ran at iterations 0 and 2 only: the target moved, and is not the online encoder
    assert not th.equal(objective.target_encoder.head[0].weight, objective.encoder.head[0].weight)
