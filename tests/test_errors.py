"""sb3_vpcpm.errors: each error keeps its builtin base, the package raises only these for what a user can cause, and
the command line prints exactly these (and OS errors about a file) as one line, the traceback under --debug."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import click
import pytest
from click.testing import CliRunner
from gymnasium import spaces

from sb3_vpcpm import errors
from sb3_vpcpm.cli import main
from sb3_vpcpm.cli._common import user_errors

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_vpcpm"

BUILTIN_BASES = {
    errors.InvalidArgumentError: ValueError,
    errors.InvalidRecordError: ValueError,
    errors.IntegrityError: errors.InvalidRecordError,
    errors.IncompatibleError: ValueError,
    errors.NotFoundError: FileNotFoundError,
    errors.AlreadyExistsError: FileExistsError,
    errors.FolderInUseError: OSError,
    errors.WriteError: OSError,
    errors.HubConnectionError: ConnectionError,
    errors.HubAccessError: PermissionError,
    errors.RenderingError: RuntimeError,
    errors.NotEnoughMemoryError: MemoryError,
    errors.MissingDependencyError: ImportError,
    errors.TrainingDivergedError: FloatingPointError,
}


def test_every_error_is_a_vpcpm_error_and_keeps_its_builtin_base():
    assert set(errors.__all__) == {cls.__name__ for cls in BUILTIN_BASES} | {"VPCPMError"}
    for cls, base in BUILTIN_BASES.items():
        assert issubclass(cls, errors.VPCPMError) and issubclass(cls, base), cls


def test_the_older_names_are_the_same_classes():
    from sb3_vpcpm.algorithms import TrainingDivergedError
    from sb3_vpcpm.fileio import FolderInUseError
    from sb3_vpcpm.pretraining.dataset import DatasetError
    from sb3_vpcpm.pretraining.trainer import NonFiniteLossError, RepresentationCollapseError

    assert TrainingDivergedError is errors.TrainingDivergedError and FolderInUseError is errors.FolderInUseError
    assert issubclass(DatasetError, errors.InvalidRecordError)
    assert issubclass(NonFiniteLossError, errors.TrainingDivergedError)
    assert issubclass(RepresentationCollapseError, errors.VPCPMError)


#: The builtins a user's input used to surface as; the package builds none of them itself any more.
USER_FACING_BUILTINS = {"ValueError", "FileNotFoundError", "FileExistsError", "OSError", "MemoryError", "ImportError",
                        "ConnectionError", "PermissionError", "FloatingPointError"}


def test_the_package_raises_its_own_errors_for_what_users_cause():
    # Raised or returned (hub.py builds the error of a failed download): any construction of such a builtin.
    found = [f"{path.relative_to(PACKAGE)}:{node.lineno} builds {node.func.id}"
             for path in sorted(PACKAGE.rglob("*.py")) for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in USER_FACING_BUILTINS]
    assert found == []


# --- what users meet, by type ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def encoder_folder(tmp_path_factory):
    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder

    folder = tmp_path_factory.mktemp("enc") / "encoder"
    save_encoder(PixelEncoder(observation_shape=(9, 32, 32), n_layers=2, n_filters=4, features_dim=8), folder)
    return folder


def test_load_encoder_errors_by_type(encoder_folder, tmp_path):
    import shutil

    from sb3_vpcpm.artifacts import check_encoder_compatibility, load_encoder, save_encoder

    with pytest.raises(errors.NotFoundError):
        load_encoder(tmp_path / "nowhere")
    encoder, config = load_encoder(encoder_folder)
    with pytest.raises(errors.AlreadyExistsError):
        save_encoder(encoder, encoder_folder, overwrite=False)
    with pytest.raises(errors.IncompatibleError):  # 6 channels: two stacked frames, the encoder takes three
        check_encoder_compatibility(config, spaces.Box(0, 255, (6, 32, 32), "uint8"))
    tampered = tmp_path / "tampered"
    shutil.copytree(encoder_folder, tampered)
    record = json.loads((tampered / "config.json").read_text())
    record["weights_sha256"] = "0" * 64
    (tampered / "config.json").write_text(json.dumps(record))
    with pytest.raises(errors.IntegrityError):
        load_encoder(tampered)
    record["format_version"] = 10**6
    (tampered / "config.json").write_text(json.dumps(record))
    with pytest.raises(errors.IncompatibleError, match="newer than this sb3_vpcpm"):
        load_encoder(tampered)
    (tampered / "config.json").write_text("{not json")
    with pytest.raises(errors.InvalidRecordError):
        load_encoder(tampered)


def test_argument_and_spec_errors_by_type(tmp_path):
    from sb3_vpcpm.envs import parse_task
    from sb3_vpcpm.sweep import check_spec

    with pytest.raises(errors.InvalidArgumentError):
        parse_task("cartpole-nosuchtask")
    with pytest.raises(errors.InvalidRecordError):
        check_spec({"name": "x", "tasks": []})


# --- the command line -------------------------------------------------------------------------------------------

def _command(exc: BaseException) -> click.Command:
    @click.command()
    @user_errors
    def command() -> None:
        raise exc

    return command


def test_the_cli_prints_a_vpcpm_error_as_one_line():
    result = CliRunner().invoke(_command(errors.IncompatibleError("the encoder takes 84-px frames: render 84")))
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)
    assert result.output.strip() == "Error: the encoder takes 84-px frames: render 84"


def test_a_bug_keeps_its_traceback():
    result = CliRunner().invoke(_command(ValueError("operands could not be broadcast together")))
    assert type(result.exception) is ValueError and "Error:" not in result.output


def test_an_os_error_about_a_file_is_one_line_and_one_without_a_file_is_not():
    result = CliRunner().invoke(_command(PermissionError(13, "Permission denied", "/out")))
    assert result.exit_code == 1 and result.output.strip() == "Error: [Errno 13] Permission denied: '/out'"
    result = CliRunner().invoke(_command(OSError("something inside a library")))
    assert type(result.exception) is OSError


def test_debug_shows_the_traceback_of_a_real_command(tmp_path, monkeypatch):
    monkeypatch.delenv("SB3_VPCPM_DEBUG", raising=False)
    args = ["evaluate", str(tmp_path / "nowhere"), "--episodes", "1"]
    plain = CliRunner().invoke(main, args)
    assert plain.exit_code == 1 and plain.output.startswith("Error: ") and "Traceback" not in plain.output
    debug = CliRunner().invoke(main, ["--debug", *args])
    assert isinstance(debug.exception, errors.NotFoundError)
    monkeypatch.setenv("SB3_VPCPM_DEBUG", "1")
    assert isinstance(CliRunner().invoke(main, args).exception, errors.NotFoundError)


# --- what users cause, from the command line: each one line, none a traceback -----------------------------------

def _one_line(result) -> str:
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert result.output.startswith("Error: ") and "Traceback" not in result.output
    return result.output


def test_a_sweep_without_its_extra_says_what_to_install(tmp_path, monkeypatch):
    import sys

    spec = tmp_path / "spec.yaml"
    spec.write_text("name: x\ntasks: [cartpole-swingup]\n")
    monkeypatch.setitem(sys.modules, "yaml", None)  # as if pyyaml were not installed
    output = _one_line(CliRunner().invoke(main, ["sweep", str(spec)]))
    assert "pip install 'sb3-vpcpm[sweep]'" in output
    from sb3_vpcpm.sweep import load_spec, run_sweep

    with pytest.raises(errors.MissingDependencyError):
        load_spec(spec)
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(errors.MissingDependencyError, match="sb3-vpcpm sweep needs ray"):
        run_sweep({"name": "x", "tasks": ["cartpole-swingup"]})


def test_a_report_of_an_eval_csv_that_is_not_text_is_one_line(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "eval.csv").write_bytes(b"env_steps,agent_steps\n\xff\xfe\x00garbage\n")
    output = _one_line(CliRunner().invoke(main, ["report", str(tmp_path / "run"), "--out", str(tmp_path / "r")]))
    assert "not UTF-8 text" in output


@pytest.mark.parametrize("low", ["abc", -1, [1, 2]])
def test_a_space_with_bounds_of_the_wrong_kind_is_an_invalid_record(low):
    from sb3_vpcpm.serialization import box_from_json

    with pytest.raises(errors.InvalidRecordError, match="low and high must be numbers of uint8"):
        box_from_json({"type": "Box", "dtype": "uint8", "shape": [3, 16, 16], "low": low, "high": 255},
                      "observation_space")


def test_settings_out_of_bounds_in_a_file_name_the_file():
    from sb3_vpcpm.settings import AgentSettings, paper_settings

    record = {**paper_settings("cartpole", "rad").to_dict(), "batch_size": -5}
    with pytest.raises(errors.InvalidRecordError, match=r"^agent/config.json: settings: batch_size must be"):
        AgentSettings.from_dict(record, "agent/config.json: settings")


def test_zoo_with_an_env_nobody_registers_is_one_line():
    pytest.importorskip("rl_zoo3")
    output = _one_line(CliRunner().invoke(main, ["zoo", "--algo", "rad", "--env", "VPCPM/nosuch-task-v0",
                                                 "--gym-packages", "sb3_vpcpm", "-conf", "zoo_configs/rad_scratch.py"]))
    assert "--env VPCPM/nosuch-task-v0 is not a registered env" in output


def test_a_run_record_that_could_not_be_read_back_is_refused_before_anything_is_written(tmp_path):
    from sb3_vpcpm.training import train_agent

    with pytest.raises(errors.InvalidRecordError, match="label must be a string of at most 1024 characters, got 2000"):
        train_agent("cartpole-swingup", "rad", None, "frozen", env_steps=100, out=tmp_path / "run", label="x" * 2000)
    assert not (tmp_path / "run").exists()
