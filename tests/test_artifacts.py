import hashlib
import json
import os
import stat
import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from safetensors.torch import save_file

from sb3_vpcpm import artifacts, hub
from sb3_vpcpm.artifacts import (
    CONFIG_NAME,
    WEIGHTS_FORMAT,
    WEIGHTS_NAME,
    artifact_folder,
    check_encoder_compatibility,
    load_encoder,
    read_encoder_config,
    save_encoder,
)
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.envs import PixelSpec
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.version import __version__

PIXEL_SPEC = PixelSpec("cartpole", "swingup", 48, 3, 8, 0, "fast")


def _encoder(seed: int = 0) -> PixelEncoder:
    th.manual_seed(seed)
    return PixelEncoder((9, 40, 40), features_dim=16, n_filters=8, n_layers=2)


@pytest.fixture
def artifact(tmp_path):
    config = {
        "pixel_spec": PIXEL_SPEC.to_dict(),
        "objective": {"name": "vpcpm", "hyperparameters": {"lr": 1e-3}},
    }
    return save_encoder(_encoder(), tmp_path / "enc", config, model_card="# card\n")


def _rewrite_weights(folder, tensors, metadata=None, update_sha=True):
    """Replace the weights file with ``tensors`` and (optionally) record its sha256 in config.json."""
    save_file(
        tensors,
        str(folder / WEIGHTS_NAME),
        metadata={"format": WEIGHTS_FORMAT} if metadata is None else metadata,
    )
    if update_sha:
        _set_sha(folder)


def _set_sha(folder):
    config = json.loads((folder / CONFIG_NAME).read_text())
    config["weights_sha256"] = hashlib.sha256((folder / WEIGHTS_NAME).read_bytes()).hexdigest()
    (folder / CONFIG_NAME).write_text(json.dumps(config))


def _state(folder):
    return {k: v.clone() for k, v in load_encoder(folder)[0].state_dict().items()}


@pytest.mark.parametrize("dtype", [th.float32, th.float16])
def test_round_trip(tmp_path, dtype):
    encoder = _encoder()
    path = save_encoder(encoder, tmp_path / "enc", {"iterations": 7}, dtype=dtype)
    loaded, config = load_encoder(path)
    assert loaded.architecture() == encoder.architecture()
    for key, value in encoder.state_dict().items():
        got = loaded.state_dict()[key]
        assert got.dtype == th.float32
        if dtype == th.float32:
            assert th.equal(got, value), key
        else:
            assert th.equal(got, value.half().float()), key
    assert config["weights_dtype"] == str(dtype).removeprefix("torch.")
    assert config["iterations"] == 7
    x = th.rand(3, 9, 40, 40)
    tol = 0 if dtype == th.float32 else 2e-2
    assert th.allclose(loaded(x), encoder(x), atol=tol)


def test_an_artifact_folder_is_readable_by_others(artifact):
    # tempfile.mkdtemp makes the staging folder 0700, and the rename into place would keep it
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(artifact.stat().st_mode) == 0o777 & ~umask


def test_float16_halves_the_file(tmp_path):
    full = save_encoder(_encoder(), tmp_path / "a") / WEIGHTS_NAME
    half = save_encoder(_encoder(), tmp_path / "b", dtype=th.float16) / WEIGHTS_NAME
    assert half.stat().st_size < 0.55 * full.stat().st_size


def test_config_keys(artifact):
    config = json.loads((artifact / CONFIG_NAME).read_text())
    assert config["format"] == "sb3_vpcpm-encoder" and config["format_version"] == 1
    assert config["architecture"] == {
        "observation_shape": [9, 40, 40],
        "features_dim": 16,
        "n_filters": 8,
        "n_layers": 2,
    }
    assert config["image_size"] == 40 and config["frame_stack"] == 3
    assert config["package_version"] == __version__
    assert config["weights_sha256"] == hashlib.sha256((artifact / WEIGHTS_NAME).read_bytes()).hexdigest()
    assert config["pixel_spec"]["render_profile"] == "fast"
    assert config["objective"]["name"] == "vpcpm"
    assert (artifact / "README.md").read_text() == "# card\n"
    with open(artifact / WEIGHTS_NAME, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    assert header["__metadata__"] == {"format": "sb3_vpcpm.encoder"}
    # No pickle anywhere in the folder.
    assert sorted(p.name for p in artifact.iterdir()) == ["README.md", CONFIG_NAME, WEIGHTS_NAME]


def test_inconsistent_caller_config(tmp_path):
    with pytest.raises(VPCPMError, match="frame_stack"):
        save_encoder(_encoder(), tmp_path / "x", {"frame_stack": 2})
    with pytest.raises(VPCPMError, match="image_size"):
        save_encoder(_encoder(), tmp_path / "x", {"image_size": 100})
    with pytest.raises(VPCPMError, match="JSON"):
        save_encoder(_encoder(), tmp_path / "x", {"bad": object()})
    assert not (tmp_path / "x").exists()


def test_overwrite(artifact):
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_encoder(_encoder(1), artifact, overwrite=False)
    before = _state(artifact)
    save_encoder(_encoder(1), artifact)
    after = _state(artifact)
    assert not th.equal(before["head.0.weight"], after["head.0.weight"])
    assert not (artifact / "README.md").exists()  # the folder was replaced as a whole
    assert sorted(p.name for p in artifact.parent.iterdir()) == ["enc"]  # no temp or old folders left


def test_refuses_to_replace_a_folder_that_is_not_an_artifact(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not an encoder artifact"):
        save_encoder(_encoder(), tmp_path / "data")
    assert (tmp_path / "data" / "precious.txt").read_text() == "keep me"


@pytest.mark.parametrize("fail_at", ["write", "swap"])
def test_crash_leaves_old_artifact_intact(artifact, monkeypatch, fail_at):
    before = _state(artifact)
    files_before = {p.name: p.read_bytes() for p in artifact.iterdir()}
    if fail_at == "write":
        real = artifacts._fsync_write

        def write(path, data):
            if path.name == CONFIG_NAME:
                raise OSError("disk full")
            real(path, data)

        monkeypatch.setattr(artifacts, "_fsync_write", write)
    else:
        real_rename = artifacts.os.rename

        def rename(src, dst):
            if ".tmp-" in str(src):
                raise OSError("crash during swap")
            real_rename(src, dst)

        monkeypatch.setattr(artifacts.os, "rename", rename)
    with pytest.raises(OSError):
        save_encoder(_encoder(1), artifact)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in artifact.iterdir()} == files_before
    assert all(th.equal(before[k], v) for k, v in _state(artifact).items())
    assert sorted(p.name for p in artifact.parent.iterdir()) == ["enc"]


# --------------------------------------------------------------------------- bad files
def test_pickle_under_the_safetensors_name(artifact):
    th.save(_encoder().state_dict(), artifact / WEIGHTS_NAME)
    with pytest.raises(VPCPMError, match=r"encoder\.safetensors.*pickle"):
        load_encoder(artifact)
    _set_sha(artifact)  # even with a matching sha256, never unpickled
    with pytest.raises(VPCPMError, match=r"not a valid safetensors file.*pickle"):
        load_encoder(artifact)


@pytest.mark.parametrize("damage", ["truncated", "random", "empty", "huge_header"])
def test_unreadable_weights(artifact, damage):
    path = artifact / WEIGHTS_NAME
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    damaged = {
        "truncated": data[: len(data) // 2],
        "random": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "empty": b"",
        "huge_header": (2**60).to_bytes(8, "little") + data[8:],
    }[damage]
    path.write_bytes(damaged)
    _set_sha(artifact)
    with pytest.raises(VPCPMError, match=r"encoder\.safetensors is not a valid safetensors file"):
        load_encoder(artifact)


def test_corrupted_bytes_fail_the_sha256(artifact):
    path = artifact / WEIGHTS_NAME
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the tensor data: the header still parses
    path.write_bytes(bytes(data))
    with pytest.raises(VPCPMError, match=r"encoder\.safetensors has sha256 .* config\.json records"):
        load_encoder(artifact)


def test_replaced_weights_fail_the_sha256(artifact):
    _rewrite_weights(artifact, _encoder(5).state_dict(), update_sha=False)
    with pytest.raises(VPCPMError, match="sha256"):
        load_encoder(artifact)


def test_missing_and_unexpected_keys(artifact):
    tensors = dict(_encoder().state_dict())
    del tensors["head.1.bias"]
    tensors["head.9.weight"] = th.zeros(3)
    _rewrite_weights(artifact, tensors)
    with pytest.raises(VPCPMError) as info:
        load_encoder(artifact)
    message = str(info.value)
    assert "encoder.safetensors" in message
    assert "missing key 'head.1.bias'" in message and "unexpected key 'head.9.weight'" in message


def test_wrong_dtype_and_shape(artifact):
    tensors = dict(_encoder().state_dict())
    tensors["head.0.bias"] = tensors["head.0.bias"].double()
    tensors["convs.0.weight"] = th.zeros(8, 9, 5, 5)
    _rewrite_weights(artifact, tensors)
    with pytest.raises(VPCPMError) as info:
        load_encoder(artifact)
    message = str(info.value)
    assert "'head.0.bias' has dtype torch.float64" in message
    assert "'convs.0.weight' has shape (8, 9, 5, 5), expected (8, 9, 3, 3)" in message


def test_foreign_safetensors_metadata(artifact):
    _rewrite_weights(artifact, dict(_encoder().state_dict()), metadata={"format": "pt"})
    with pytest.raises(VPCPMError, match="not written by sb3_vpcpm"):
        load_encoder(artifact)


def test_never_partly_loaded(artifact, monkeypatch):
    tensors = dict(_encoder().state_dict())
    del tensors["head.1.bias"]
    _rewrite_weights(artifact, tensors)
    calls = []
    real = PixelEncoder.load_state_dict
    monkeypatch.setattr(
        PixelEncoder, "load_state_dict", lambda self, *a, **k: calls.append(1) or real(self, *a, **k)
    )
    with pytest.raises(VPCPMError):
        load_encoder(artifact)
    assert calls == []  # rejected before any tensor is copied into a module


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda c: c.update(format="something-else"), "not an sb3_vpcpm encoder config"),
        (lambda c: c.update(format_version=99), "upgrade sb3_vpcpm"),
        (lambda c: c.pop("weights_sha256"), "lacks the keys"),
        (lambda c: c.update(weights_dtype="int8"), "weights_dtype"),
        (lambda c: c.update(image_size=84), "does not match"),
    ],
)
def test_bad_config(artifact, edit, match):
    config = json.loads((artifact / CONFIG_NAME).read_text())
    edit(config)
    (artifact / CONFIG_NAME).write_text(json.dumps(config))
    with pytest.raises(VPCPMError, match=match):
        load_encoder(artifact)


def test_config_not_json(artifact):
    (artifact / CONFIG_NAME).write_text("{not json")
    with pytest.raises(VPCPMError, match=r"config\.json is not valid JSON"):
        load_encoder(artifact)


def test_missing_files(artifact, tmp_path):
    (artifact / WEIGHTS_NAME).unlink()
    with pytest.raises(FileNotFoundError, match=r"encoder\.safetensors is missing"):
        load_encoder(artifact)
    (artifact / CONFIG_NAME).unlink()
    with pytest.raises(FileNotFoundError, match=r"config\.json is missing"):
        load_encoder(artifact)
    with pytest.raises(FileNotFoundError, match="No encoder artifact"):
        load_encoder(tmp_path / "nowhere")


# --------------------------------------------------------------------------- specs
def test_resolve_local_paths(artifact):
    assert artifact_folder(str(artifact)) == artifact.resolve()
    assert artifact_folder(artifact / WEIGHTS_NAME) == artifact.resolve()
    assert read_encoder_config(artifact / CONFIG_NAME)["image_size"] == 40
    with pytest.raises(VPCPMError, match="is a file"):
        artifact_folder(artifact / "README.md")


def test_hub_specs_are_for_the_hub_module(artifact, monkeypatch):
    with pytest.raises(VPCPMError, match=r"hub spec.*sb3_vpcpm\.load_encoder"):
        artifacts.load_encoder("hub:org/name@main")
    seen = []
    monkeypatch.setattr(hub, "resolve", lambda spec: seen.append(spec) or artifact)
    encoder, _ = hub.load_encoder("hub:org/name@0123")
    assert seen == ["hub:org/name@0123"] and encoder.image_size == 40
    assert hub.resolve_encoder_path(artifact) == artifact.resolve()


# --------------------------------------------------------------------------- compatibility
def _config(artifact):
    return read_encoder_config(artifact)


def test_compatibility_shapes(artifact):
    config = _config(artifact)
    with pytest.raises(VPCPMError, match=r"\(9, 40, 40\).*\(6, 48, 48\)"):
        check_encoder_compatibility(config, spaces.Box(0, 255, (6, 48, 48), np.uint8))
    with pytest.raises(VPCPMError, match=r"\(9, 40, 40\).*\(9, 32, 32\)"):
        check_encoder_compatibility(config, spaces.Box(0, 255, (9, 32, 32), np.uint8))
    with pytest.raises(VPCPMError, match="image observations"):
        check_encoder_compatibility(config, spaces.Box(-1, 1, (5,), np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert (
            check_encoder_compatibility(config, spaces.Box(0, 255, (9, 48, 48), np.uint8), PIXEL_SPEC) == []
        )


def test_compatibility_warnings(artifact):
    config = _config(artifact)
    space = spaces.Box(0, 255, (9, 48, 48), np.uint8)
    other_profile = PixelSpec("cartpole", "balance", 48, 3, 8, 0, "paper")
    with pytest.warns(UserWarning, match="render_profile='fast'.*render_profile='paper'"):
        messages = check_encoder_compatibility(config, space, other_profile)
    assert len(messages) == 1  # same domain, other task: no transfer warning
    other_domain = PixelSpec("walker", "walk", 48, 3, 2, 0, "fast").to_dict()
    with pytest.warns(UserWarning, match="pretrained on cartpole-swingup.*walker-walk"):
        check_encoder_compatibility(config, space, other_domain)
    other_camera = PixelSpec("cartpole", "swingup", 48, 3, 8, 1, "fast")
    with pytest.warns(UserWarning, match="camera_id"):
        check_encoder_compatibility(config, space, other_camera)
