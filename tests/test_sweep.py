"""Sweeps on a local Ray with 2 CPUs, at tiny scale: they complete, start again skipping everything, retry a
killed worker (whose run resumes from its checkpoint) and report a failing run while the others finish."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from sb3_vpcpm.callbacks import read_eval_csv  # noqa: E402
from sb3_vpcpm.errors import VPCPMError  # noqa: E402
from sb3_vpcpm.sweep import (  # noqa: E402
    check_jobs,
    check_spec,
    load_spec,
    narrow,
    pid_file,
    plan,
    run_job,
    run_sweep,
)

SPECS = Path(__file__).resolve().parents[1] / "sweeps"
TRAIN_ARGS = {"env_steps": 160, "eval_freq": 10_000, "eval_episodes": 1, "render_profile": "fast",
              "algo_overrides": {"batch_size": 8, "buffer_size": 500, "learning_starts": 10, "image_size": 48,
                                 "crop_size": 40},
              "policy_overrides": {"net_arch": [16], "features_extractor_kwargs": {"n_filters": 4, "n_layers": 2}}}


def tiny_spec(**train):
    return check_spec({
        "name": "tiny",
        "tasks": ["cartpole-swingup", "cartpole-balance"],
        "collect": {"args": {"transitions": 250, "image_size": 48, "render_profile": "fast"}},
        "pretrain": {"args": {"iterations": 2, "batch_size": 8, "image_size": 40, "n_filters": 4, "n_layers": 2}},
        "probe": {"args": {"max_frames": 40}},
        "train": {"grid": {"algo": ["rad"], "encoder": ["pretrained"], "mode": ["frozen"], "seed": [0, 1]},
                  "args": {**TRAIN_ARGS, **train}},
    })


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_a_sweep_completes_and_a_second_start_skips_everything(local_ray, tmp_path):
    spec = tiny_spec()
    status = run_sweep(spec, tmp_path, on_update=lambda s: None)
    assert len(status) == 10 and set(status.values()) == {"done"}, status
    for run_id in status:
        assert (tmp_path / run_id).exists(), run_id
    assert (tmp_path / "report" / "results.md").is_file() and (tmp_path / "report" / "probes.md").is_file()
    # each job ran in a worker process of its own (the package as it was when the job started, not as a reused
    # worker imported it for an earlier job)
    pids = [int(f.read_text()) for f in (tmp_path / ".workers").glob("*.pid")]
    assert len(pids) == len(status) and len(set(pids)) == len(pids), pids
    again = run_sweep(spec, tmp_path, on_update=lambda s: None)
    assert set(again.values()) == {"skipped"}


def test_a_killed_worker_is_retried_and_its_run_resumes(local_ray, tmp_path):
    spec = check_spec({"tasks": ["cartpole-swingup"],
                       "train": {"grid": {"encoder": ["scratch"]},
                                 "args": {**TRAIN_ARGS, "env_steps": 1600, "eval_freq": 400, "checkpoint_every": 160,
                                          "keep_buffer": False}}})
    (job,) = plan(spec)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(run_sweep(spec, tmp_path, on_update=lambda s: None)))
    thread.start()
    out, deadline = tmp_path / job.run_id, time.monotonic() + 240
    while not ((out / "checkpoint" / "config.json").is_file() and pid_file(tmp_path, job).is_file()):
        assert time.monotonic() < deadline and thread.is_alive(), "the run never checkpointed"
        time.sleep(0.2)
    os.kill(int(pid_file(tmp_path, job).read_text()), signal.SIGKILL)
    thread.join(timeout=300)
    assert result == {job.run_id: "done"}
    meta = json.loads((out / "run.json").read_text())
    assert len(meta["resumes"]) == 1 and 0 < meta["resumes"][0] < 200, meta.get("resumes")
    steps = [row["env_steps"] for row in read_eval_csv(out / "eval.csv")]
    assert steps == [0, 400, 800, 1200, 1600], "eval.csv complete, without duplicate rows"


def test_a_failing_run_is_reported_and_the_others_finish(local_ray, tmp_path):
    # (a negative seed no longer reaches a job: check_spec refuses it) a folder that is not a run's fails its job
    spec = check_spec({"tasks": ["cartpole-swingup"],
                       "train": {"grid": {"encoder": ["scratch"], "seed": [0, 1]}, "args": TRAIN_ARGS}})
    good, bad = "runs/cartpole-swingup-rad-scratch-finetune-s0", "runs/cartpole-swingup-rad-scratch-finetune-s1"
    (tmp_path / bad).mkdir(parents=True)
    (tmp_path / bad / "notes.txt").write_text("not a run")
    status = run_sweep(spec, tmp_path, on_update=lambda s: None)
    assert status[good] == "done" and status[bad].startswith("failed: ") and "is not a run folder" in status[bad]
    assert (tmp_path / bad / "notes.txt").read_text() == "not a run"


@pytest.mark.parametrize("path", sorted(SPECS.glob("*.yaml")), ids=lambda p: p.stem)
def test_the_shipped_specs_plan(path):
    check_jobs(load_spec(path), str(path))
    jobs = plan(load_spec(path))
    ids = [job.run_id for job in jobs]
    assert len(ids) == len(set(ids)) and jobs
    for job in jobs:  # every upstream job is planned before the jobs that wait for it
        assert all(ids.index(need) < ids.index(job.run_id) for need in job.needs), job.run_id
        # and a job waits for every output it reads: a probe whose encoder is already there (so its pretrain
        # job is skipped) once started while its dataset was still being collected
        reads = {job.args[key] for key in ("data", "encoder") if job.args.get(key) in ids}
        assert reads == set(job.needs), job.run_id


@pytest.mark.parametrize(("name", "profile"), [("table2", "paper"), ("table2-cpu", "fast"), ("table3-cpu", "fast")])
def test_every_arm_renders_like_the_pretraining_data(name, profile):
    # the scratch arm once rendered train's default profile while the pretrained arm rendered its encoder's
    train = [job for job in plan(load_spec(SPECS / f"{name}.yaml")) if job.stage == "train"]
    assert {job.args["render_profile"] for job in train} == {profile}
    spec = load_spec(SPECS / f"{name}.yaml")
    spec["train"]["args"] = {**spec["train"].get("args", {}), "render_profile": "paper"}
    assert {job.args["render_profile"] for job in plan(spec) if job.stage == "train"} == {"paper"}  # train's own wins


def test_table2_plans_the_papers_grid():
    jobs = plan(load_spec(SPECS / "table2.yaml"))
    train = [job for job in jobs if job.stage == "train"]
    assert len(train) == 6 * 2 * 2 * 5  # tasks x algorithms x initialisations x seeds
    assert {job.args["env_steps"] for job in train} == {100_000}
    pretrained = [job for job in train if job.args["encoder"] is not None]
    assert all(job.needs == (job.args["encoder"],) for job in pretrained)


def test_a_task_that_is_also_a_transfer_target_plans_each_run_once():
    spec = check_spec({"tasks": ["cartpole-swingup", "cartpole-balance"],
                       "transfer": {"cartpole-swingup": ["cartpole-swingup", "cartpole-balance"]},
                       "train": {"grid": {"algo": ["rad"], "encoder": ["scratch", "pretrained"], "mode": ["finetune"],
                                          "seed": [0]}}})
    train = {job.run_id: job for job in plan(spec) if job.stage == "train"}
    assert sorted(train) == [
        "runs/cartpole-balance-rad-scratch-finetune-s0",
        "runs/cartpole-balance-rad-vpcpm-finetune-s0",
        "runs/cartpole-balance-rad-vpcpm-from-cartpole-swingup-finetune-s0",
        "runs/cartpole-swingup-rad-scratch-finetune-s0",
        "runs/cartpole-swingup-rad-vpcpm-finetune-s0",
    ]
    assert train["runs/cartpole-balance-rad-vpcpm-from-cartpole-swingup-finetune-s0"].args["encoder"] == \
        "encoders/cartpole-swingup-vpcpm"
    assert train["runs/cartpole-balance-rad-vpcpm-finetune-s0"].args["encoder"] == "encoders/cartpole-balance-vpcpm"


def test_bad_specs_are_refused_naming_the_key():
    with pytest.raises(VPCPMError, match="unknown keys"):
        check_spec({"tasks": ["cartpole-swingup"], "trian": {}})
    with pytest.raises(VPCPMError, match="num_cpus and num_gpus"):
        check_spec({"tasks": ["cartpole-swingup"], "train": {"resources": {"cpus": 1}}})
    with pytest.raises(VPCPMError, match="'scratch' or 'pretrained'"):
        check_spec({"tasks": ["cartpole-swingup"], "train": {"grid": {"encoder": ["random"]}}})


def test_a_spec_that_does_not_parse_is_one_line_naming_the_file(tmp_path):
    for name, text, message in (("broken.yaml", "tasks: [cartpole-swingup\ntrain: {", "is not valid YAML: .*line 2"),
                                ("broken.toml", "tasks = [", "is not valid TOML: .*end of document")):
        (tmp_path / name).write_text(text)
        with pytest.raises(VPCPMError, match=rf"{name.replace('.', '[.]')} {message}"):
            load_spec(tmp_path / name)


@pytest.mark.parametrize(("edit", "message"), [
    ({"tasks": ["cartpole-swingup", "foo-bar"]}, "Unknown task 'foo-bar'"),
    ({"transfer": {"cartpole-swingup": ["cartpole-swingupp"]}}, "Unknown task 'cartpole-swingupp'"),
    ({"train": {"grid": {"algo": ["sac"]}}}, r"train\.grid\.algo values are rad, drq"),
    ({"train": {"grid": {"mode": ["freeze"]}}}, r"train\.grid\.mode values are frozen, finetune"),
    ({"train": {"args": {"env_stepz": 100}}}, r"train\.args has \['env_stepz'\], which train_agent does not take"),
    ({"train": {"args": {"seed": 3}}}, r"train\.args has \['seed'\].*the sweep sets itself"),
    ({"pretrain": {"args": {"iteration": 10}}}, r"pretrain\.args has \['iteration'\]"),
    ({"collect": {"args": {"transition": 10}}}, r"collect\.args has \['transition'\]"),
    ({"probe": {"args": {"holdout": 0.3}}}, r"probe\.args has \['holdout'\]"),
])
def test_a_spec_s_typos_are_refused_before_ray_starts(edit, message, tmp_path, monkeypatch):
    import ray

    spec = check_spec({"tasks": ["cartpole-swingup"], **edit})
    with pytest.raises(VPCPMError, match=message):
        check_jobs(spec)

    def no_ray(*args, **kwargs):
        raise AssertionError("ray.init was reached")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_ray)
    with pytest.raises(VPCPMError, match=message):  # before Ray, and before any job of the spec
        run_sweep(spec, tmp_path / "root", on_update=lambda s: None)
    assert not (tmp_path / "root").exists()


def test_every_stage_marks_itself_running_before_its_work(tmp_path, monkeypatch):
    # A probe writes its output only at the end: the live table once showed it pending while it ran.
    import sb3_vpcpm.pretraining.probe as probe_module

    job = next(job for job in plan(tiny_spec()) if job.stage == "probe")
    seen = []

    def fake_probe(encoder, data, **kwargs):
        seen.append(pid_file(tmp_path, job).read_text())
        raise RuntimeError("stop here")

    monkeypatch.setattr(probe_module, "probe_encoder", fake_probe)
    with pytest.raises(RuntimeError, match="stop here"):
        run_job(job, str(tmp_path), 1, "cpu")
    assert seen == [str(os.getpid())]


@pytest.mark.parametrize("checkpointed", [False, True])
def test_a_spec_s_extend_carries_on_begun_runs_and_starts_the_others(tmp_path, monkeypatch, checkpointed):
    import sb3_vpcpm.training as training

    spec = check_spec({"tasks": ["cartpole-swingup"], "train": {"grid": {"encoder": ["scratch"]},
                                                               "args": {**TRAIN_ARGS, "extend": True}}})
    check_jobs(spec)
    (job,) = plan(spec)
    if checkpointed:
        (tmp_path / job.run_id / "checkpoint").mkdir(parents=True)
        (tmp_path / job.run_id / "checkpoint" / "config.json").write_text("{}")
    calls = []
    monkeypatch.setattr(training, "train_agent", lambda **kwargs: calls.append(kwargs))
    run_job(job, str(tmp_path), 1, "cpu")
    # a run with nothing to extend starts (extend=True without resume is refused by train_agent)
    assert calls[0]["resume"] is checkpointed and calls[0]["extend"] is checkpointed


def test_ready_encoders_need_no_pretraining(tmp_path):
    spec = load_spec(SPECS / "agents.yaml")
    jobs = plan(spec)
    assert {job.stage for job in jobs} == {"train"} and not any(job.needs for job in jobs)
    train = {job.run_id: job for job in jobs}
    assert len(train) == 6 * 3 + 6  # three seeds on the shipped encoder, one frozen random control, per task
    shipped = train["runs/cartpole-swingup-rad-vpcpm-frozen-s0"].args
    assert Path(shipped["encoder"]) == (Path.cwd() / "models" / "cartpole-swingup")
    assert shipped["label"] == "RAD frozen vpcpm" and shipped["env_steps"] == 100_000
    assert train["runs/cartpole-swingup-rad-scratch-frozen-s0"].args["label"] == "RAD frozen random (control)"
    hub_spec = check_spec({**spec, "encoders": "hub:org/vpcpm-{task}@main"})
    assert plan(hub_spec)[0].args["encoder"] == "hub:org/vpcpm-finger-spin@main"
    for bad in ("models/cartpole-swingup", 3):
        with pytest.raises(VPCPMError, match="'encoders' is a folder or hub spec template"):
            check_spec({**spec, "encoders": bad})
    with pytest.raises(VPCPMError, match="no collect, pretrain or probe"):
        check_spec({**spec, "collect": {"args": {"image_size": 84}}})
    with pytest.raises(VPCPMError, match="no other braces"):
        check_spec({**spec, "encoders": "models/{task}-{seed}"})
    no_profile = {**spec, "train": {**spec["train"], "args": {"env_steps": 100}}}
    with pytest.raises(VPCPMError, match=r"set train\.args\.render_profile"):
        check_spec(no_profile)


def test_a_spec_without_train_builds_and_probes_encoders_only():
    iterations = {}  # the rebuilds: twice the shipped 2500 iterations, four times for two tasks
    for name in ("encoders-cpu", "encoders-cpu-4x"):
        jobs = plan(load_spec(SPECS / f"{name}.yaml"))
        assert {job.stage for job in jobs} == {"collect", "pretrain", "probe"}
        pretrain = [job for job in jobs if job.stage == "pretrain"]
        assert all(job.needs == (job.args["data"],) for job in pretrain)
        for job in pretrain:
            assert job.run_id.removeprefix("encoders/").removesuffix("-vpcpm") not in iterations, job.run_id
            iterations[job.run_id.removeprefix("encoders/").removesuffix("-vpcpm")] = job.args["iterations"]
    assert iterations == {"finger-spin": 5000, "reacher-easy": 5000, "cheetah-run": 5000, "walker-walk": 5000,
                          "cartpole-swingup": 10000, "ball_in_cup-catch": 10000}
    narrowed = plan(narrow(load_spec(SPECS / "encoders-cpu-4x.yaml"), ["cartpole-swingup"], [0, 1]))
    assert [job.stage for job in narrowed] == ["collect", "pretrain", "probe"]


def test_a_run_on_an_encoder_since_replaced_is_reported_not_skipped(local_ray, tmp_path):
    # a ready encoder (sweeps/agents.yaml's models/{task}) replaced by a rebuild after its agents were trained
    from sb3_vpcpm.artifacts import save_encoder
    from sb3_vpcpm.encoder import PixelEncoder

    def encoder(seed):
        import torch as th

        th.manual_seed(seed)
        spec = dict(domain="cartpole", task="swingup", image_size=48, frame_stack=3, action_repeat=8, camera_id=0,
                    render_profile="fast")
        save_encoder(PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2),
                     tmp_path / "models" / "cartpole-swingup",
                     {"pixel_spec": spec, "training": {"augmentation": {"name": "random_crop", "size": 40}}})

    encoder(0)
    spec = check_spec({
        "name": "agents", "tasks": ["cartpole-swingup"], "encoders": str(tmp_path / "models" / "{task}"),
        "train": {"grid": {"algo": ["rad"], "encoder": ["pretrained"], "mode": ["frozen"], "seed": [0]},
                  "args": TRAIN_ARGS}})
    root = tmp_path / "root"
    assert set(run_sweep(spec, root, report=False, on_update=lambda s: None).values()) == {"done"}
    assert set(run_sweep(spec, root, report=False, on_update=lambda s: None).values()) == {"skipped"}
    run = root / "runs" / "cartpole-swingup-rad-vpcpm-frozen-s0"
    before = (run / "run.json").read_bytes()
    encoder(1)  # other weights in the same folder
    (status,) = run_sweep(spec, root, report=False, on_update=lambda s: None).values()
    assert status.startswith("failed: runs/cartpole-swingup-rad-vpcpm-frozen-s0 was trained with encoder weights")
    assert "move the finished run away" in status
    assert (run / "run.json").read_bytes() == before, "the finished run is kept as it was"
    encoder(0)  # the encoder it was trained with again: a run of other settings (a default changed since) is not done
    record = json.loads(before)
    record["settings"]["output_activation"] = "tanh"
    (run / "run.json").write_text(json.dumps(record))
    (status,) = run_sweep(spec, root, report=False, on_update=lambda s: None).values()
    assert status.startswith("failed: runs/cartpole-swingup-rad-vpcpm-frozen-s0 ran with other settings"), status
    assert "output_activation 'tanh', now 'none'" in status


def test_the_sweep_command_narrows_the_spec_and_exits_1_naming_failed_jobs(tmp_path, monkeypatch):
    import sys

    import yaml
    from click.testing import CliRunner

    import sb3_vpcpm.sweep
    from sb3_vpcpm.cli import main

    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(tiny_spec()))
    calls = []

    def fake_run_sweep(spec, root, **kwargs):
        calls.append((spec, root, kwargs))
        return {"cartpole-swingup-rad-vpcpm-frozen-s3": "done", "cartpole-swingup-rad-vpcpm-frozen-s4": "failed: boom"}

    monkeypatch.setattr(sb3_vpcpm.sweep, "run_sweep", fake_run_sweep)
    result = CliRunner().invoke(main, ["sweep", str(path), "--task", "cartpole-swingup", "--seeds", "3,4",
                                       "--root", str(tmp_path / "root"), "--no-report", "--max-retries", "0"])
    assert result.exit_code == 1, result.output
    assert "1 of 2 jobs done or already done, 1 failed" in result.output
    assert "Error: failed: cartpole-swingup-rad-vpcpm-frozen-s4" in result.output
    (spec, root, kwargs), = calls
    assert spec["tasks"] == ["cartpole-swingup"] and root == str(tmp_path / "root")
    assert sorted(job.args["seed"] for job in plan(spec) if job.stage == "train") == [3, 4]
    assert kwargs["report"] is False and kwargs["max_retries"] == 0
    result = CliRunner().invoke(main, ["sweep", str(path), "--seeds", "0,one"])
    assert result.exit_code == 2 and "'0,one' is not a comma-separated list of integers" in result.output
    result = CliRunner().invoke(main, ["sweep", str(path), "--task", "walker-walk"])
    assert result.exit_code == 1 and "--task ['walker-walk'] is not in the spec's tasks" in result.output
    assert len(calls) == 1, "a refused command runs nothing"
    monkeypatch.setitem(sys.modules, "yaml", None)  # as without the sweep extra (pyyaml, ray) installed
    result = CliRunner().invoke(main, ["sweep", str(path)])
    assert result.exit_code == 1 and "sb3-vpcpm sweep needs yaml" in result.output
    assert "pip install 'sb3-vpcpm[sweep]'" in result.output
