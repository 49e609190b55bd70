"""The encoder's and the agent's config.json as typed records: every shipped file reads into its record, the typed
fields are the file's values, the mapping view is the file's JSON, and a record is checked again when changed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from gymnasium import spaces

from sb3_vpcpm.artifact_format import Architecture, EncoderConfig, parse_encoder_config
from sb3_vpcpm.errors import IncompatibleError, InvalidRecordError

MODELS = Path(__file__).resolve().parents[1] / "models"
ENCODERS = sorted(p.parent for p in MODELS.glob("*/config.json"))
AGENTS = sorted(p.parent for p in (MODELS / "agents").glob("*/config.json"))


@pytest.mark.parametrize("folder", ENCODERS, ids=[p.name for p in ENCODERS])
def test_every_shipped_encoder_config_reads_as_its_record(folder):
    from sb3_vpcpm.artifacts import read_encoder_config

    raw = json.loads((folder / "config.json").read_text())
    config = read_encoder_config(folder)
    assert isinstance(config, EncoderConfig) and isinstance(config.architecture, Architecture)
    assert config.architecture.to_dict() == raw["architecture"] and config.image_size == raw["image_size"]
    assert config.frame_stack == raw["frame_stack"] and config.weights_sha256 == raw["weights_sha256"]
    assert config.architecture.channels == 3 * config.frame_stack
    assert dict(config) == raw and config.to_dict() == raw  # the mapping view is the file, key for key
    assert config.pixel_spec == raw["pixel_spec"] and config.render_profile == raw["pixel_spec"]["render_profile"]
    assert config.augmentation == raw["training"]["augmentation"]["name"]
    assert config.objective == raw["objective"]["name"]
    assert parse_encoder_config(config.to_dict()) == config


def test_a_changed_encoder_config_is_checked_as_a_read_one():
    config = parse_encoder_config(json.loads((ENCODERS[0] / "config.json").read_text()))
    probed = config.replace(probe={"r2_mean": 0.5})
    assert probed["probe"] == {"r2_mean": 0.5} and probed.architecture == config.architecture
    with pytest.raises(InvalidRecordError, match="weights_sha256 must be 64"):
        config.replace(weights_sha256="abc")
    with pytest.raises(InvalidRecordError, match="frame_stack 2 does not match the 9 input channels"):
        config.replace(frame_stack=2)
    with pytest.raises(IncompatibleError, match="newer than this sb3_vpcpm"):
        config.replace(format_version=2)
    with pytest.raises(TypeError):  # read-only
        config["probe"] = {}  # type: ignore[index]


@pytest.mark.parametrize("folder", AGENTS, ids=[p.name for p in AGENTS])
def test_every_shipped_agent_config_reads_as_its_record(folder):
    from sb3_vpcpm.agents import AgentConfig, Counters, read_agent_config
    from sb3_vpcpm.settings import AgentSettings

    raw = json.loads((folder / "config.json").read_text())
    config = read_agent_config(folder)
    assert isinstance(config, AgentConfig) and dict(config) == raw
    assert config.algo == raw["algo"] and config.settings == AgentSettings.from_dict(raw["settings"])
    assert config.counters == Counters(**raw["counters"])
    assert isinstance(config.observation_space, spaces.Box)
    assert list(config.observation_space.shape) == raw["observation_space"]["shape"]
    assert config.files == raw["files"] and config.critics is raw.get("critics", True)
    assert config.encoder_weights == raw.get("encoder_weights", "stored")
    assert config.pixel_spec == raw["pixel_spec"] and config.pending_gradient_steps == 0


def test_an_agent_config_with_a_bad_pending_count_is_refused(tmp_path):
    import shutil

    from sb3_vpcpm.agents import read_agent_config

    folder = tmp_path / "agent"
    shutil.copytree(AGENTS[0], folder)
    raw = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**raw, "pending_gradient_steps": -3}))
    with pytest.raises(InvalidRecordError, match="pending_gradient_steps must be a count"):
        read_agent_config(folder)
