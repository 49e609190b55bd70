import copy
import json
import pickle
import shutil

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_vpcpm import buffers, torch_layers
from sb3_vpcpm.artifacts import save_encoder
from sb3_vpcpm.augmentations import center_crop
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.torch_layers import VPCPMExtractor, vpcpm_policy_kwargs


def _box(channels=9, size=48):
    return spaces.Box(0, 255, (channels, size, size), np.uint8)


def _make_artifact(folder, size=40, seed=0, **arch):
    th.manual_seed(seed)
    encoder = PixelEncoder((9, size, size), **arch)
    spec = {
        "domain": "cartpole",
        "task": "swingup",
        "image_size": 48,
        "frame_stack": 3,
        "action_repeat": 8,
        "camera_id": 0,
        "render_profile": "fast",
    }
    return encoder, save_encoder(encoder, folder, {"pixel_spec": spec})


@pytest.fixture
def artifact(tmp_path):
    return _make_artifact(tmp_path / "enc")


def _encoder_tensors(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert th.equal(a[key], b[key]), key


# --------------------------------------------------------------------------- PixelEncoder
@pytest.mark.parametrize(
    ("shape", "n_layers", "conv_shape"),
    [((9, 84, 84), 4, (32, 35, 35)), ((9, 40, 40), 4, (32, 13, 13)), ((3, 64, 64), 2, (32, 29, 29))],
)
def test_encoder_shapes_and_range(shape, n_layers, conv_shape):
    encoder = PixelEncoder(shape, features_dim=20, n_layers=n_layers)
    assert encoder.conv_output_shape == conv_shape  # (32, 35, 35) at 84x84 is the paper's figure
    assert encoder.n_flatten == int(np.prod(conv_shape))
    assert (
        encoder.observation_shape == shape and encoder.image_size == shape[1] and encoder.features_dim == 20
    )
    x = th.rand(5, *shape)
    out = encoder(x)
    assert out.shape == (5, 20)
    assert out.abs().max() <= 1.0
    conv = encoder.forward_conv(x)
    assert conv.shape == (5, encoder.n_flatten)
    assert th.equal(encoder.forward_head(conv), out)


def test_encoder_architecture_rebuilds_it():
    encoder = PixelEncoder(_box(6, 44), features_dim=12, n_filters=8, n_layers=3)
    architecture = json.loads(json.dumps(encoder.architecture()))
    assert architecture == {
        "observation_shape": [6, 44, 44],
        "features_dim": 12,
        "n_filters": 8,
        "n_layers": 3,
    }
    rebuilt = PixelEncoder(**architecture)
    assert rebuilt.conv_output_shape == encoder.conv_output_shape
    assert rebuilt.state_dict().keys() == encoder.state_dict().keys()


def test_encoder_init_is_delta_orthogonal():
    encoder = PixelEncoder((9, 40, 40))
    conv = encoder.convs[2].weight
    assert th.count_nonzero(conv[:, :, 0, :]) == 0 and th.count_nonzero(conv[:, :, 1, 1]) > 0
    centre = encoder.convs[2].weight[:, :, 1, 1]
    gram = centre @ centre.T
    assert th.allclose(gram, gram[0, 0] * th.eye(32), atol=1e-4)


@pytest.mark.parametrize(
    ("shape", "match"), [((9, 40, 48), "square"), ((40, 40), r"\(C, H, W\)"), ((3, 8, 8), "too small")]
)
def test_encoder_bad_shapes(shape, match):
    with pytest.raises(VPCPMError, match=match):
        PixelEncoder(shape)


# --------------------------------------------------------------------------- VPCPMExtractor
def test_extractor_output_and_center_crop():
    extractor = VPCPMExtractor(_box(9, 48), features_dim=24, image_size=40, precision="fp32")
    assert extractor.features_dim == 24 and extractor.image_size == 40
    x = th.rand(4, 9, 48, 48)
    out = extractor(x)
    assert out.shape == (4, 24) and out.abs().max() <= 1.0
    assert th.equal(out, extractor.encoder(center_crop(x, 40)))
    cropped = x[..., 1:41, 3:43]  # training batches arrive already cropped: used as they are
    assert th.equal(extractor(cropped), extractor.encoder(cropped))


def test_extractor_rejects_incompatible_shapes(artifact):
    _, path = artifact
    with pytest.raises(VPCPMError, match=r"\(9, 40, 40\).*\(9, 32, 32\)"):
        VPCPMExtractor(_box(9, 32), encoder=path)
    with pytest.raises(VPCPMError, match=r"\(9, 40, 40\).*\(6, 48, 48\)"):
        VPCPMExtractor(_box(6, 48), encoder=path)
    with pytest.raises(VPCPMError, match=r"\(9, 64, 64\).*\(9, 48, 48\)"):
        VPCPMExtractor(_box(9, 48), image_size=64)
    with pytest.raises(VPCPMError, match="features_dim=50"):
        VPCPMExtractor(_box(9, 48), encoder=path, features_dim=32)
    with pytest.raises(VPCPMError, match="image_size=44"):
        VPCPMExtractor(_box(9, 48), encoder=path, image_size=44)


def test_extractor_holds_the_artifact_weights_from_construction(artifact, monkeypatch):
    encoder, path = artifact
    expected = _encoder_tensors(encoder)
    extractor = VPCPMExtractor(_box(), encoder=path, precision="fp32")
    _assert_same(_encoder_tensors(extractor.encoder), expected)  # before any forward pass
    x = th.rand(2, 9, 48, 48)
    th.testing.assert_close(extractor(x), encoder(center_crop(x, 40)), atol=1e-6, rtol=1e-5)
    # forward never reads the artifact
    monkeypatch.setattr(torch_layers, "load_encoder", lambda *a: pytest.fail("forward read the artifact"))
    shutil.rmtree(path)
    th.testing.assert_close(extractor(x), encoder(center_crop(x, 40)), atol=1e-6, rtol=1e-5)


def test_unpickled_kwargs_hold_the_artifact_weights(artifact):
    """Policy kwargs sent through pickle (a Ray or multiprocessing worker, SB3's load) still build the artifact's
    encoder where the artifact is; a copy of a fresh reference stays fresh."""
    encoder, path = artifact
    kwargs = vpcpm_policy_kwargs(path)["features_extractor_kwargs"]
    reference = kwargs["encoder"]
    assert not reference.from_saved_model and copy.deepcopy(reference) is reference
    restored = pickle.loads(pickle.dumps(kwargs))
    assert restored["encoder"].from_saved_model and restored["encoder"] == reference
    built = VPCPMExtractor(_box(), **restored)
    _assert_same(_encoder_tensors(built.encoder), _encoder_tensors(encoder))


def test_unpickled_kwargs_without_the_artifact_wait_for_a_state_dict(artifact):
    """Without the artifact (deleted, another machine, changed) the extractor builds, refuses to run with its
    random weights, and runs once a state dict (SAC.load's) is loaded."""
    encoder, path = artifact
    kwargs = vpcpm_policy_kwargs(path, features_extractor_kwargs={"precision": "fp32"})["features_extractor_kwargs"]
    restored = pickle.loads(pickle.dumps(kwargs))
    saved = VPCPMExtractor(_box(), **kwargs).state_dict()
    _make_artifact(path, seed=1)  # changed: not these weights
    changed = VPCPMExtractor(_box(), **pickle.loads(pickle.dumps(kwargs)))
    shutil.rmtree(path)
    built = VPCPMExtractor(_box(), **restored)
    assert built.encoder.image_size == 40
    x = th.rand(2, 9, 48, 48)
    for extractor in (built, changed):
        with pytest.raises(RuntimeError, match="rebuilt from pickled policy kwargs"):
            extractor(x)
        holder = th.nn.ModuleDict({"extractor": extractor, "head": th.nn.Linear(extractor.features_dim, 1)})
        holder.load_state_dict({"head.weight": th.zeros(1, extractor.features_dim), "head.bias": th.zeros(1)},
                               strict=False)  # the heads only (set_parameters(exact_match=False)): still waiting
        with pytest.raises(RuntimeError, match="rebuilt from pickled policy kwargs"):
            extractor(x)
        extractor.load_state_dict(saved)
        th.testing.assert_close(extractor(x), encoder(center_crop(x, 40)), atol=1e-6, rtol=1e-5)
    direct = VPCPMExtractor(_box(), **restored)
    direct.encoder.load_state_dict(encoder.state_dict())  # into the encoder itself: the weights arrived too
    th.testing.assert_close(direct(x), encoder(center_crop(x, 40)), atol=1e-6, rtol=1e-5)
    with pytest.raises(FileNotFoundError, match="No encoder artifact"):
        VPCPMExtractor(_box(), **kwargs)


def test_extractor_refuses_a_changed_artifact(tmp_path):
    _, path = _make_artifact(tmp_path / "enc")
    kwargs = vpcpm_policy_kwargs(path)["features_extractor_kwargs"]
    _make_artifact(tmp_path / "enc", seed=1)
    with pytest.raises(VPCPMError, match="changed since these policy kwargs were made"):
        VPCPMExtractor(_box(), **kwargs)


def test_frozen_extractor():
    """freeze=True fixes the convs (buffers), the projection stays trainable; freeze='all' fixes everything."""
    extractor = VPCPMExtractor(_box(), image_size=40, freeze=True)
    trainable = VPCPMExtractor(_box(), image_size=40)
    assert [name for name, _ in extractor.named_parameters()] == [
        "encoder.head.0.weight", "encoder.head.0.bias", "encoder.head.1.weight", "encoder.head.1.bias"]
    assert all(not t.requires_grad for k, t in extractor.state_dict(keep_vars=True).items() if "convs" in k)
    assert extractor.state_dict().keys() == trainable.state_dict().keys()
    extractor.train()
    assert extractor.training and not extractor.encoder.training
    assert extractor(th.rand(2, 9, 48, 48)).requires_grad  # through the projection only
    assert not extractor.conv_features(th.rand(2, 9, 48, 48)).requires_grad
    whole = VPCPMExtractor(_box(), image_size=40, freeze="all")
    assert list(whole.parameters()) == [] and not whole(th.rand(2, 9, 48, 48)).requires_grad
    extractor.load_state_dict(trainable.state_dict())
    _assert_same(_encoder_tensors(extractor), _encoder_tensors(trainable))


# --------------------------------------------------------------------------- vpcpm_policy_kwargs
def test_policy_kwargs(tmp_path):
    _, path = _make_artifact(tmp_path / "enc", features_dim=16)
    kwargs = vpcpm_policy_kwargs(path, freeze=True, n_critics=3, features_extractor_kwargs={"n_layers": 4})
    assert kwargs["net_arch"] == [1024, 1024] and kwargs["n_critics"] == 3
    assert kwargs["features_extractor_class"] is VPCPMExtractor
    extractor_kwargs = kwargs["features_extractor_kwargs"]
    reference = extractor_kwargs["encoder"]
    config = json.loads((path / "config.json").read_text())
    assert reference.source == str(path.resolve()) and reference.sha256 == config["weights_sha256"]
    assert extractor_kwargs == {"encoder": reference, "freeze": "convs", "features_dim": 16, "image_size": 40,
                                "n_filters": 32, "n_layers": 4}
    assert len(repr(kwargs)) < 400, "a reference and the architecture, not the artifact's config"
    assert vpcpm_policy_kwargs(path, features_dim=16, net_arch=[8])["net_arch"] == [8]
    with pytest.raises(VPCPMError, match="features_dim=50 but the encoder"):
        vpcpm_policy_kwargs(path, features_dim=50)
    scratch = vpcpm_policy_kwargs()["features_extractor_kwargs"]
    assert scratch == {"encoder": None, "freeze": False, "features_dim": 50}
    with pytest.raises(FileNotFoundError, match="No encoder artifact"):
        vpcpm_policy_kwargs(tmp_path / "missing")


# --------------------------------------------------------------------------- with SB3's SAC
def _sac(env, policy_kwargs, crop=None, **kwargs):
    buffer_kwargs = {"augmentation": "crop", "image_size": crop} if crop else {}
    settings = dict(buffer_size=250, batch_size=16, learning_starts=40, seed=0, device="cpu")
    return SAC(
        "CnnPolicy",
        env,
        policy_kwargs=policy_kwargs,
        replay_buffer_class=buffers.PixelReplayBuffer,
        replay_buffer_kwargs=buffer_kwargs,
        **{**settings, **kwargs},
    )


def _extractors(model):
    return {
        "actor": model.actor.features_extractor,
        "critic": model.critic.features_extractor,
        "critic_target": model.critic_target.features_extractor,
    }


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory):
    """A CnnPolicy fine-tuned on 40x40 random crops of a 48x48 env, from an artifact."""
    folder = tmp_path_factory.mktemp("finetune")
    encoder, path = _make_artifact(folder / "enc")
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=0)
    model = _sac(env, vpcpm_policy_kwargs(path, net_arch=[16]), crop=40)
    model.learn(70)
    return model, encoder, path, folder


def test_every_extractor_holds_the_artifact_right_after_construction(tmp_path):
    encoder, path = _make_artifact(tmp_path / "enc")
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=0)
    for freeze in (False, True):
        model = _sac(env, vpcpm_policy_kwargs(path, freeze=freeze, net_arch=[16]), crop=40)
        for extractor in _extractors(model).values():
            _assert_same(_encoder_tensors(extractor.encoder), _encoder_tensors(encoder))
        state = model.policy.state_dict()
        for key, value in _encoder_tensors(encoder).items():
            assert th.equal(state[f"critic.features_extractor.encoder.{key}"], value), key


def test_finetune_changes_every_encoder(finetuned):
    model, encoder, _, _ = finetuned
    for name, extractor in _extractors(model).items():
        changed = _encoder_tensors(extractor.encoder)
        assert all(not th.equal(changed[k], v) for k, v in _encoder_tensors(encoder).items()), name


def test_acting_center_crops_48_to_40(finetuned):
    model, _, _, _ = finetuned
    obs = np.random.default_rng(0).integers(0, 256, (3, 9, 48, 48), dtype=np.uint8)
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (3, 1)
    cropped = th.as_tensor(obs[..., 4:44, 4:44]).float() / 255
    with th.no_grad():
        features = model.actor.features_extractor.encode(cropped)  # under the precision policy, as acting
        expected = th.tanh(model.actor.mu(model.actor.latent_pi(features))).numpy()
    np.testing.assert_allclose(actions, expected, atol=1e-6)


def test_saved_agent_loads_without_the_artifact(finetuned, monkeypatch):
    model, _, path, folder = finetuned
    obs = np.random.default_rng(1).integers(0, 256, (4, 9, 48, 48), dtype=np.uint8)
    expected, _ = model.predict(obs, deterministic=True)
    model.save(folder / "agent.zip")
    shutil.rmtree(path)
    monkeypatch.setattr(torch_layers, "load_encoder", lambda *a: pytest.fail("SAC.load re-read the artifact"))
    loaded = SAC.load(folder / "agent.zip", device="cpu")
    actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    for name, extractor in _extractors(loaded).items():
        _assert_same(_encoder_tensors(extractor), _encoder_tensors(_extractors(model)[name]))


def test_freeze_keeps_every_encoder_bit_identical(tmp_path):
    encoder, path = _make_artifact(tmp_path / "enc")
    env = make_dmc_env("cartpole", "swingup", image_size=48, render_profile="fast", seed=1)
    model = _sac(env, vpcpm_policy_kwargs(path, freeze=True, net_arch=[16]), crop=40)
    heads_before = {k: v.clone() for k, v in model.critic.state_dict().items() if k.startswith("qf")}
    model.learn(70)
    expected = {k: v for k, v in _encoder_tensors(encoder).items() if k.startswith("convs.")}
    for name, extractor in _extractors(model).items():
        assert not extractor.encoder.training, name
        _assert_same({k: v for k, v in _encoder_tensors(extractor.encoder).items() if k.startswith("convs.")},
                     expected)
    heads_after = model.critic.state_dict()
    assert any(not th.equal(v, heads_after[k]) for k, v in heads_before.items())  # the critic did learn


def test_cnn_policy_on_64px_cartpole(tmp_path):
    _, path = _make_artifact(tmp_path / "enc", size=64, features_dim=32)
    env = make_dmc_env("cartpole", "swingup", image_size=64, render_profile="fast", seed=2)
    model = _sac(env, vpcpm_policy_kwargs(path, net_arch=[16]), train_freq=4, learning_starts=100)
    model.learn(200)
    assert model.num_timesteps == 200 and model.replay_buffer.size() > 0


def test_the_extractor_runs_under_the_precision_policy(monkeypatch):
    from sb3_vpcpm import precision

    extractor = VPCPMExtractor(_box(9, 40), features_dim=16, precision="bf16")
    x = th.rand(4, 9, 40, 40)
    features = extractor(x)
    assert features.dtype == th.float32 and extractor.encoder.convs[0].weight.is_contiguous(
        memory_format=th.channels_last)
    th.testing.assert_close(features, extractor.encoder(x), atol=0.05, rtol=0)  # bf16 against fp32
    assert not th.equal(features, extractor.encoder(x))
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    auto = VPCPMExtractor(_box(9, 40), features_dim=16)
    auto.load_state_dict(extractor.state_dict())
    assert th.equal(auto(x), auto.encoder(x)), "auto is fp32 where bf16 is emulated"


class _Buffer:
    """What a replay buffer lends the batches it samples for SB3's SAC (a StockSACBatch): its EncodedBatches."""

    def __init__(self):
        self.encoded_batches = torch_layers.EncodedBatches()


def _sampled(batch, buffer):
    return torch_layers.StockSACBatch.mark(batch, buffer)


def test_frozen_extractors_encode_each_batch_once(artifact, monkeypatch):
    """The actor's, critic's and target's copies of one frozen artifact share the batches of a buffer that they
    encode (the conv passes; each projects them with its own weights)."""
    _, path = artifact
    kwargs = vpcpm_policy_kwargs(path, freeze=True)["features_extractor_kwargs"]
    extractors = [VPCPMExtractor(_box(), **kwargs) for _ in range(3)]
    calls = []
    real = PixelEncoder.forward_conv
    monkeypatch.setattr(PixelEncoder, "forward_conv", lambda self, x: calls.append(len(x)) or real(self, x))
    obs, next_obs = th.rand(8, 9, 48, 48), th.rand(8, 9, 48, 48)
    buffer = _Buffer()
    outputs = [extractor(_sampled(batch.clone(), buffer)) for batch in (obs, next_obs, obs, next_obs)
               for extractor in extractors]
    assert calls == [8, 8], "two distinct batches: two encoder passes"
    for i in range(3):
        assert th.equal(outputs[i], outputs[6 + i]) and th.equal(outputs[3 + i], outputs[9 + i])
    changed = obs.clone()
    changed[3, 0, 10, 10] += 0.5  # one pixel differs: encoded again
    extractors[0](_sampled(changed, buffer))
    assert calls == [8, 8, 8]
    random = VPCPMExtractor(_box(), image_size=40, freeze=True)  # other weights: never the artifact's features
    random(_sampled(obs, buffer))
    assert calls == [8, 8, 8, 8]
    extractors[0](_sampled(obs.clone(), _Buffer()))  # another buffer's batches: its own
    extractors[0](obs.clone())  # a batch of no buffer: encoded at each call
    extractors[1](obs.clone())
    assert calls == [8] * 7


def test_the_memo_never_returns_stale_features(artifact):
    """An input changed in place, weights changed in place, and features computed under inference mode are
    never served from the memo."""
    _, path = artifact
    kwargs = vpcpm_policy_kwargs(path, freeze=True, features_extractor_kwargs={"precision": "fp32"})
    extractor = VPCPMExtractor(_box(), **kwargs["features_extractor_kwargs"])
    buffer = _Buffer()
    x = _sampled(th.rand(8, 9, 48, 48), buffer)
    first = extractor(x)
    x.copy_(th.rand(8, 9, 48, 48))
    th.testing.assert_close(extractor(x), extractor.encoder(center_crop(x, 40)), atol=1e-6, rtol=1e-5)
    assert not th.allclose(extractor(x), first)
    other = _make_artifact(path.parent / "other", seed=3)[0]
    before = extractor(x)
    extractor.encoder.load_state_dict(other.state_dict())  # in place, below the extractor
    th.testing.assert_close(extractor(x), other(center_crop(x, 40)), atol=1e-6, rtol=1e-5)
    assert not th.allclose(extractor(x), before)
    y = _sampled(th.rand(8, 9, 48, 48), buffer)
    with th.inference_mode():
        extractor(y)
    head = th.nn.Linear(extractor.features_dim, 1)
    head(extractor(y)).sum().backward()  # an inference tensor here could not be saved for backward
    assert head.weight.grad is not None
