"""run.json as one typed record: every recorded run of results/runs reads (versions 0 and 1), a record survives
its round trip, and a malformed or newer file is refused by type before anything uses it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from sb3_vpcpm.errors import IncompatibleError, InvalidRecordError
from sb3_vpcpm.run_format import (
    RESUMED_FIELDS,
    RUN_FORMAT_VERSION,
    RunRecord,
    parse_run_record,
    read_run_record,
    write_run_record,
)

RESULTS = Path(__file__).resolve().parents[1] / "results" / "runs"
RECORDED = sorted(RESULTS.rglob("run.json"))


def test_the_recorded_runs_of_both_versions_are_here():
    records = [json.loads(path.read_text()) for path in RECORDED]
    assert any("format" not in record for record in records) and any("format" in record for record in records)


@pytest.mark.parametrize("path", RECORDED, ids=[str(p.relative_to(RESULTS)) for p in RECORDED])
def test_every_recorded_run_reads_and_round_trips(path):
    record = read_run_record(path.parent)
    saved = json.loads(path.read_text())
    assert record.task == saved["task"] and record.seed == saved["seed"] and record.env_steps == saved["env_steps"]
    assert record.wall_time_s == saved.get("wall_time_s")
    assert record.settings == saved.get("settings") and record.algo_kwargs == saved.get("algo_kwargs")
    written = record.to_dict()
    assert written["format_version"] == RUN_FORMAT_VERSION
    assert {key: value for key, value in written.items() if key in saved} == {
        key: value for key, value in saved.items() if key in written}
    assert parse_run_record(written) == record


def _record() -> RunRecord:
    return read_run_record(next(path for path in RECORDED if "precision" in json.loads(path.read_text())).parent)


def test_write_then_read_is_the_same_record(tmp_path):
    record = dataclasses.replace(_record(), resumes=(1250, 5000), wall_time_s=12.5, folder_bytes=3)
    path = write_run_record(tmp_path, record)
    assert path == tmp_path / "run.json" and read_run_record(path) == record
    assert set(record.resumed()) == set(RESUMED_FIELDS)
    assert dataclasses.replace(record, env_steps=record.env_steps * 2).resumed() == record.resumed()
    assert dataclasses.replace(record, seed=7).resumed() != record.resumed()


def test_unset_optional_fields_are_left_out():
    record = dataclasses.replace(_record(), precision=None, resumes=(), wall_time_s=None, folder_bytes=None)
    assert not {"precision", "resumes", "wall_time_s", "folder_bytes", "algo_kwargs"} & set(record.to_dict())


@pytest.mark.parametrize(("change", "message"), [
    ({"seed": -1}, "seed must be an integer"),
    ({"seed": True}, "seed must be an integer"),
    ({"env_steps": 10**12}, "env_steps must be an integer"),
    ({"eval_episodes": 0}, "eval_episodes must be an integer"),
    ({"task": "cartpole"}, "task must be DOMAIN-TASK"),
    ({"task": ["cartpole-swingup"]}, "task must be a string"),
    ({"algo": "ppo"}, "algo must be rad or drq"),
    ({"mode": "half"}, "algo must be rad or drq and mode"),
    ({"encoder_weights_sha256": "debb"}, "64 hex digits"),
    ({"pixel_spec": [1, 2]}, "pixel_spec must be a JSON object"),
    ({"precision": {"encoder": "fp8", "heads": "fp32"}}, "precision must map"),
    ({"resumes": [1, "2"]}, "resumes must be a list"),
    ({"wall_time_s": float("nan")}, "wall_time_s must be"),
    ({"cache_features": "yes"}, "cache_features must be true or false"),
    ({"format": "sb3_vpcpm-agent"}, "is not a run record"),
    ({"format_version": "1"}, "format_version must be an integer"),
])
def test_a_malformed_record_is_refused_by_type(tmp_path, change, message):
    (tmp_path / "run.json").write_text(json.dumps({**_record().to_dict(), **change}))
    with pytest.raises(InvalidRecordError, match=message):
        read_run_record(tmp_path)


def test_a_newer_record_is_incompatible_not_malformed(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({**_record().to_dict(), "format_version": RUN_FORMAT_VERSION + 1}))
    with pytest.raises(IncompatibleError, match="upgrade sb3_vpcpm"):
        read_run_record(tmp_path)
    (tmp_path / "run.json").write_text("[]")
    with pytest.raises(InvalidRecordError, match="holds a JSON list"):
        read_run_record(tmp_path)
