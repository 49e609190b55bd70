"""Agent folders written by someone else, malformed or hostile: each is refused in one line (``Error: ...``, exit
1) before anything is built or downloaded, never a traceback, never a silent load of non-finite numbers."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import struct
from pathlib import Path

import pytest
import torch as th
from click.testing import CliRunner
from safetensors.torch import load_file, save_file

from sb3_vpcpm import hub as sb3_hub
from sb3_vpcpm.agent_format import CONFIG_NAME, OPTIMIZERS_NAME, POLICY_NAME
from sb3_vpcpm.agents import load_agent
from sb3_vpcpm.cli import main
from sb3_vpcpm.errors import IntegrityError, InvalidRecordError
from sb3_vpcpm.serialization import sha256_file
from sb3_vpcpm.training import CHECKPOINT_DIR, export_run

try:
    from conftest import tiny_run
except ImportError:  # tests/ imported as a package
    from tests.conftest import tiny_run

@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("run") / "run", keep_buffer=True)


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory):
    return export_run(run, tmp_path_factory.mktemp("shared") / "agent", episodes=1, seed=7)


def _copy(exported: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(exported, tmp_path / "agent"))


#: Stands for a value nested 950 deep, written out as text (json.dumps of it would itself recurse too deeply).
NESTED = "<nested 950 deep>"


def _edit_config(folder: Path, edit, allow_nan: bool = False) -> None:
    config = json.loads((folder / CONFIG_NAME).read_text())
    edit(config)
    text = json.dumps(config, allow_nan=allow_nan)
    (folder / CONFIG_NAME).write_text(text.replace(json.dumps(NESTED), '{"a": ' * 950 + "{}" + "}" * 950))


def _rehash(folder: Path, name: str) -> None:
    """Record ``name``'s new sha256 in the config, as a careful forger would."""
    _edit_config(folder, lambda c: c["files"].update({name: sha256_file(folder / name)}))


def _one_line_refusal(folder: Path) -> str:
    result = CliRunner().invoke(main, ["evaluate", str(folder), "--episodes", "1"])
    assert result.exit_code == 1, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit), f"a traceback: {result.exception!r}"
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


def _set(path: tuple[str, ...], value):
    def edit(config):
        target = config
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return edit


def _delete(path: tuple[str, ...]):
    def edit(config):
        target = config
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return edit


EXTRACTOR = ("policy_kwargs", "features_extractor_kwargs")
CONFIG_CASES = {
    "settings with an extra key": (_set(("settings", "bogus"), 1), "settings"),
    "settings without a key": (_delete(("settings", "image_size")), "settings"),
    "settings that are not a mapping": (_set(("settings",), [1]), "settings"),
    "counters with an extra key": (_set(("counters", "bogus"), 1), "counters"),
    "counters without a key": (_delete(("counters", "episode_num")), "counters"),
    "num_timesteps Infinity": (_set(("counters", "num_timesteps"), math.inf), "counters"),
    "num_timesteps a float": (_set(("counters", "num_timesteps"), 1.5), "counters"),
    "n_critics true": (_set(("policy_kwargs", "n_critics"), True), "n_critics"),
    "features_dim -5": (_set((*EXTRACTOR, "features_dim"), -5), "features_dim"),
    "features_dim 16.0": (_set((*EXTRACTOR, "features_dim"), 16.0), "features_dim"),
    "n_layers true": (_set((*EXTRACTOR, "n_layers"), True), "n_layers"),
    "policy_kwargs nested 950 deep": (_set(("policy_kwargs", "optimizer_kwargs"), NESTED), "nested"),
    "an unknown policy kwarg": (_set(("policy_kwargs", "bogus"), 1), "bogus"),
    "an unknown extractor kwarg": (_set((*EXTRACTOR, "bogus"), 1), "bogus"),
    "a NaN log_ent_coef": (_set(("log_ent_coef",), math.nan), "log_ent_coef"),
    "an infinite log_ent_coef": (_set(("log_ent_coef",), math.inf), "log_ent_coef"),
    "an action space of 4096 x 1024": (_set(("action_space", "shape"), [4096, 1024]), "action_space"),
    "an action space of 4096^3": (_set(("action_space", "shape"), [4096] * 3), "action_space"),
    "a float64 observation space of 512 x 512 x 256": (
        lambda c: c["observation_space"].update(shape=[512, 512, 256], dtype="float64"), "observation_space"),
    "an observation space of 4096^3": (_set(("observation_space", "shape"), [4096] * 3), "observation_space"),
    "an encoder given as a plain spec": (_set((*EXTRACTOR, "encoder"), "hub:third/tracker@main"), "encoder"),
    "an encoder reference to an unpinned hub spec": (_set((*EXTRACTOR, "encoder"), {"encoder_reference": {
        "source": "hub:third/tracker@main", "sha256": "a" * 64}}), "pinned"),
    "an unknown optimizer kwarg": (_set(("policy_kwargs", "optimizer_kwargs"), {"bogus": 1}), "optimizer_kwargs"),
    "an optimizer that is an extractor": (_set(("policy_kwargs", "optimizer_class"), {"class": "VPCPMExtractor"}),
                                          "class"),
    "use_sde a string": (_set(("policy_kwargs", "use_sde"), "yes"), "use_sde"),
    "an encoder reference without a sha256": (_set((*EXTRACTOR, "encoder"), {"encoder_reference": {
        "source": "../encoder", "sha256": "x"}}), "encoder"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_a_malformed_agent_config_is_one_line_before_anything_is_built(exported, tmp_path, monkeypatch, case):
    edit, word = CONFIG_CASES[case]
    folder = _copy(exported, tmp_path)
    _edit_config(folder, edit, allow_nan=True)
    downloads = []
    monkeypatch.setattr(sb3_hub, "resolve", lambda *a, **k: downloads.append(a) or (_ for _ in ()).throw(
        AssertionError(f"downloaded {a}")))
    line = _one_line_refusal(folder)
    assert word in line, line
    assert not downloads, "a malformed agent made a download"


def _policy_with_header(folder: Path, edit_header) -> None:
    """Rewrite policy.safetensors' JSON header (the tensors' bytes kept), then its sha256 in the config."""
    data = (folder / POLICY_NAME).read_bytes()
    size = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + size])
    edit_header(header)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    (folder / POLICY_NAME).write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + size:])
    _rehash(folder, POLICY_NAME)


def _first_tensor(header: dict) -> str:
    return sorted(k for k in header if k != "__metadata__")[0]


def _policy_tensors(folder: Path, edit_tensors) -> None:
    tensors = load_file(folder / POLICY_NAME)
    metadata = json.loads((folder / POLICY_NAME).read_bytes()[8:8 + struct.unpack(
        "<Q", (folder / POLICY_NAME).read_bytes()[:8])[0]]).get("__metadata__")
    edit_tensors(tensors)
    save_file(tensors, folder / POLICY_NAME, metadata=metadata)
    _rehash(folder, POLICY_NAME)


def _actor_weight(tensors: dict) -> str:
    return next(k for k in sorted(tensors) if k.startswith("actor.mu") and k.endswith("weight"))


def _reshape(tensors):
    key = _actor_weight(tensors)
    tensors[key] = tensors[key].reshape(-1)[:-1].clone()


def _nan(tensors):
    key = _actor_weight(tensors)
    tensors[key] = tensors[key].clone()
    tensors[key][0, 0] = float("nan")


def _inf(tensors):
    key = _actor_weight(tensors)
    tensors[key] = tensors[key].clone()
    tensors[key][0, 0] = float("inf")


def _loop(folder: Path) -> None:
    (folder / POLICY_NAME).unlink()
    os.symlink(folder / "b.safetensors", folder / POLICY_NAME)
    os.symlink(folder / POLICY_NAME, folder / "b.safetensors")


FILE_CASES = {
    "a tensor of the wrong shape": (lambda f: _policy_tensors(f, _reshape), "shape"),
    "a NaN weight": (lambda f: _policy_tensors(f, _nan), "NaN or infinite"),
    "an infinite weight": (lambda f: _policy_tensors(f, _inf), "NaN or infinite"),
    "a header dtype that is a list": (
        lambda f: _policy_with_header(f, lambda h: h[_first_tensor(h)].update(dtype=["F32"])), POLICY_NAME),
    "a header shape of strings": (
        lambda f: _policy_with_header(f, lambda h: h[_first_tensor(h)].update(shape=["x"])), POLICY_NAME),
    "a symlink loop": (_loop, POLICY_NAME),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_a_malformed_policy_file_is_one_line(exported, tmp_path, case):
    damage, word = FILE_CASES[case]
    folder = _copy(exported, tmp_path)
    damage(folder)
    line = _one_line_refusal(folder)
    assert word in line, line


@pytest.fixture(scope="module")
def with_optimizers(run):
    return run / CHECKPOINT_DIR  # the last checkpoint: the optimizers' moments after 150 updates


@pytest.mark.parametrize("record", [
    "not a record", {"actor": "x"}, {"actor": {"param_groups": "x"}}, {"actor": {"param_groups": [{"lr": "x"}]}},
])
def test_a_malformed_optimizers_record_is_refused_as_a_value_error(with_optimizers, tmp_path, record):
    folder = Path(shutil.copytree(with_optimizers, tmp_path / "agent"))
    _edit_config(folder, _set(("optimizers",), record))
    with pytest.raises(InvalidRecordError, match="optimizers"):
        load_agent(folder, optimizers=True)


def _edit_group(edit):
    def change(config):
        edit(config["optimizers"]["actor"]["param_groups"][0])
    return change


@pytest.mark.parametrize(("edit", "word"), [
    (_edit_group(lambda g: g.update(lr="x")), "lr must be a finite number"),
    (_edit_group(lambda g: g.update(betas=[0.9])), "betas must be 2 finite numbers"),
    (_edit_group(lambda g: g.update(amsgrad=3)), "amsgrad must be true, false or null"),
    (_edit_group(lambda g: g.update(from_a_newer_torch=["x"])), "unknown to this torch"),
])
def test_malformed_optimizer_hyperparameters_are_refused(with_optimizers, tmp_path, edit, word):
    folder = Path(shutil.copytree(with_optimizers, tmp_path / "agent"))
    _edit_config(folder, edit)
    with pytest.raises(InvalidRecordError, match=word):
        load_agent(folder, optimizers=True)


def test_another_torch_s_plain_param_group_keys_are_kept(with_optimizers, tmp_path):
    folder = Path(shutil.copytree(with_optimizers, tmp_path / "agent"))
    _edit_config(folder, _edit_group(lambda g: g.update(from_a_newer_torch=False)))
    model = load_agent(folder, optimizers=True)
    assert model.actor.optimizer.param_groups[0]["from_a_newer_torch"] is False


def _optimizer_tensors(folder: Path, edit) -> None:
    tensors = load_file(folder / OPTIMIZERS_NAME)
    edit(tensors)
    save_file(tensors, folder / OPTIMIZERS_NAME, metadata={"format": "sb3_vpcpm.agent.optimizers"})
    _rehash(folder, OPTIMIZERS_NAME)


def _first_moment(tensors: dict, suffix: str = "exp_avg") -> str:
    return sorted(k for k in tensors if k.startswith("actor/") and k.endswith("/" + suffix))[0]


@pytest.mark.parametrize(("damage", "word"), [
    (lambda t: t.pop(_first_moment(t)), "no ['exp_avg']"),
    (lambda t: t.update({_first_moment(t): t[_first_moment(t)].reshape(-1)[:-1].clone()}), "of shape"),
])
def test_optimizer_moments_that_do_not_fit_are_refused(with_optimizers, tmp_path, damage, word):
    folder = Path(shutil.copytree(with_optimizers, tmp_path / "agent"))
    _optimizer_tensors(folder, damage)
    with pytest.raises(InvalidRecordError, match=re.escape(word)):
        load_agent(folder, optimizers=True)


def test_non_finite_optimizer_state_is_refused(with_optimizers, tmp_path):
    folder = Path(shutil.copytree(with_optimizers, tmp_path / "agent"))
    tensors = load_file(folder / OPTIMIZERS_NAME)
    key = sorted(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)[0]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] = float("nan")
    save_file(tensors, folder / OPTIMIZERS_NAME, metadata={"format": "sb3_vpcpm.agent.optimizers"})
    _rehash(folder, OPTIMIZERS_NAME)
    with pytest.raises(IntegrityError, match="NaN or infinite"):
        load_agent(folder, optimizers=True)


def test_the_valid_folder_still_loads_and_acts(exported):
    model = load_agent(exported)
    assert th.isfinite(th.as_tensor(model.predict(model.observation_space.sample(), deterministic=True)[0])).all()


def test_a_finished_run_leaves_no_lock_file(run):
    from sb3_vpcpm.fileio import lock_path

    assert (run / "agent").is_dir() and not lock_path(run).exists()


def test_a_folder_from_the_hub_never_reads_a_local_path(exported, tmp_path, monkeypatch):
    snapshot = tmp_path / "hub" / "models--org--agent" / "snapshots" / ("c" * 40)
    shutil.copytree(exported, snapshot)
    read = []
    from sb3_vpcpm import torch_layers

    monkeypatch.setattr(torch_layers, "local_encoder_path", lambda spec: read.append(spec))
    for source in ("/home/someone/encoder", "../../../../encoder", "~/encoder", "models/encoder"):
        _edit_config(snapshot, _set((*EXTRACTOR, "encoder"), {"encoder_reference": {"source": source,
                                                                                    "sha256": "a" * 64}}))
        with pytest.raises(InvalidRecordError, match="which a folder from the hub never reads"):
            load_agent(snapshot)
    assert not read
