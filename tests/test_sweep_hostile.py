"""A hostile or mistyped sweep spec is refused before Ray starts, in one line that names the bad value: names that
would become paths outside the sweep's root, YAML alias bombs, values the jobs would only refuse after hours, and
grids too large to plan. None of these tests starts Ray."""

from __future__ import annotations

import datetime
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

import sb3_vpcpm.sweep as sweep  # noqa: E402
from sb3_vpcpm.errors import VPCPMError  # noqa: E402
from sb3_vpcpm.sweep import Job, check_jobs, check_spec, load_spec, narrow, plan  # noqa: E402

SPECS = Path(__file__).resolve().parents[1] / "sweeps"
TASK = "cartpole-swingup"


def scratch_spec(**grid):
    return {"tasks": [TASK], "train": {"grid": {"encoder": ["scratch"], **grid}}}


def bomb(levels=5, width=10):
    """What ``yaml.safe_load`` builds from nested anchors and aliases: a few lists that share their items, whose
    repr is ``width ** (levels + 1)`` items long (a million here)."""
    value = ["lol"] * width
    for _ in range(levels):
        value = [value] * width
    return value


@pytest.fixture
def no_ray(monkeypatch):
    """``run_sweep`` fails the test if it reaches Ray."""
    ray = pytest.importorskip("ray")

    def init(*args, **kwargs):
        raise AssertionError("ray.init was reached")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", init)


def refused_before_ray(spec, root, match, **kwargs):
    with pytest.raises(VPCPMError, match=match) as info:
        sweep.run_sweep(spec, root, on_update=lambda s: None, **kwargs)
    assert not root.exists(), "nothing is written for a refused spec"
    assert "\n" not in str(info.value)
    return info.value


# ---------------------------------------------------------------------------------------------- 1. paths
@pytest.mark.parametrize(("spec", "match"), [
    ({"tasks": [TASK], "objectives": ["x/../../../victim"], "encoders": "models/{task}",
      "train": {"args": {"render_profile": "fast"}}}, r"objectives.*'x/\.\./\.\./\.\./victim'"),
    ({"tasks": [TASK], "objectives": ["../victim"]}, r"objectives.*'\.\./victim'"),
    (scratch_spec(seed=["0/../../../../etc/x"]), r"train\.grid\.seed.*'0/\.\./\.\./\.\./\.\./etc/x'"),
    ({"tasks": ["../../../victim"]}, r"tasks.*'\.\./\.\./\.\./victim'"),
    ({"tasks": ["/tmp/victim"]}, r"tasks.*'/tmp/victim'"),
    ({"tasks": ["VPCPM/cartpole-swingup-v0"]}, r"tasks.*'VPCPM/cartpole-swingup-v0'.*DOMAIN-TASK"),
    ({"tasks": [TASK], "transfer": {TASK: ["../../victim"]}}, r"transfer.*'\.\./\.\./victim'"),
    ({"tasks": [TASK], "transfer": {"../x": [TASK]}}, r"transfer.*'\.\./x'"),
    ({"name": "../../victim", "tasks": [TASK]}, r"name.*'\.\./\.\./victim'"),
    ({"name": "..", "tasks": [TASK]}, r"name.*'\.\.'"),
    (scratch_spec(algo=["rad/../../x"]), r"train\.grid\.algo.*'rad/\.\./\.\./x'"),
    (scratch_spec(mode=["../finetune"]), r"train\.grid\.mode.*'\.\./finetune'"),
])
def test_a_name_that_would_be_a_path_is_refused(spec, match, tmp_path, no_ray):
    # objectives: ["x/../../../victim"] (with encoders) once planned a train run outside the root and replaced the
    # files of an unrelated run there
    with pytest.raises(VPCPMError, match=match):
        check_spec(spec)
    refused_before_ray(spec, tmp_path / "sweep" / "root", match)
    assert list(tmp_path.iterdir()) == []


def test_every_job_s_folder_must_lie_in_the_root(tmp_path, monkeypatch, no_ray):
    # defence in depth: a plan that names a folder outside the root is refused before anything is submitted
    for run_id in ("runs/../../victim", "/tmp/victim", "runs/.."):
        jobs = [Job("train", "runs/cartpole-swingup-rad-scratch-finetune-s0", {}), Job("train", run_id, {})]
        monkeypatch.setattr(sweep, "plan", lambda spec, *args, jobs=jobs, **kwargs: jobs)
        error = refused_before_ray(check_spec(scratch_spec()), tmp_path / "root", match="outside")
        assert repr(run_id) in str(error)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- 2. alias bombs
BILLION_LAUGHS = """\
tasks: [cartpole-swingup]
collect:
  evil:
    a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
    b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
    c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
    d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
    e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
    f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
    g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
    h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]
    i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]
"""
ALIASES = "sweep specs do not use YAML anchors/aliases (&/*); write the values out"


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path):
    # ~420 bytes that once ran past 100 s at 2.5 GB (the error message formatted the expanded section); in a
    # child process with 1 GiB of address space and 60 s, so that the unfixed code fails instead of hanging
    path = tmp_path / "bomb.yaml"
    path.write_text(BILLION_LAUGHS)
    assert len(BILLION_LAUGHS) < 500

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))

    code = ("import sys\nfrom sb3_vpcpm.sweep import load_spec\ntry:\n    load_spec(sys.argv[1])\n"
            "except ValueError as e:\n    print(e)\n")
    start = time.perf_counter()
    try:
        result = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60,
                                preexec_fn=limit)
    except subprocess.TimeoutExpired:
        pytest.fail("load_spec ran for more than 60 s on a 420-byte spec")
    assert result.returncode == 0, result.stderr[-2000:]
    assert time.perf_counter() - start < 20
    assert result.stdout == f"{path}: {ALIASES} (line 4, column 8).\n"


@pytest.mark.parametrize(("text", "where"), [
    ("tasks: &t [cartpole-swingup]\n", "line 1, column 8"),
    ("tasks: [cartpole-swingup]\nname: &n x\nroot: *n\n", "line 2, column 7"),
    ("base: &b {num_cpus: 1}\ntasks: [cartpole-swingup]\ntrain: {resources: {<<: *b}}\n", "line 1, column 7"),
])
def test_any_yaml_anchor_or_alias_is_refused(text, where, tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    with pytest.raises(VPCPMError, match=rf"^{re.escape(f'{path}: {ALIASES} ({where}).')}$"):
        load_spec(path)


@pytest.mark.parametrize(("spec", "where"), [
    ({"tasks": [TASK], "collect": {"evil": bomb()}}, "collect"),
    ({"tasks": [TASK], "collect": bomb()}, "collect"),
    ({"tasks": [TASK], "train": {"resources": {"num_cpus": bomb()}}}, "resources"),
    ({"tasks": [TASK], "train": {"grid": {"algo": bomb()}}}, "algo"),
    ({"tasks": [TASK], "train": {"grid": bomb()}}, "grid"),
    ({"tasks": [TASK], "transfer": bomb()}, "transfer"),
    ({"tasks": [TASK], "encoders": bomb()}, "encoders"),
    ({"tasks": [TASK], "name": bomb()}, "name"),
    ({"tasks": bomb()}, "tasks"),
    ({"tasks": [TASK], "objectives": bomb()}, "objectives"),
    ({"tasks": [TASK], "root": bomb()}, "root"),
    ({"tasks": [TASK], "evil": bomb()}, "unknown keys"),
    ({"tasks": [TASK], "x" * 10**6: 1}, "unknown keys"),
    ({"tasks": ["x" * 10**6]}, "tasks"),
])
def test_no_message_echoes_a_whole_section(spec, where):
    # the shared lists of an alias bomb (or a very long value) once went into the message whole
    start = time.perf_counter()
    with pytest.raises(VPCPMError, match=where) as info:
        check_spec(spec)
    assert len(str(info.value)) < 1200 and "\n" not in str(info.value), str(info.value)[:2000]
    assert time.perf_counter() - start < 1


def test_check_jobs_and_narrow_bound_what_they_echo():
    for args in (bomb(), {"x" * 10**6: 1}):
        with pytest.raises(VPCPMError, match=r"train\.args") as info:
            check_jobs(check_spec({"tasks": [TASK], "train": {"args": args}}))
        assert len(str(info.value)) < 1200
    with pytest.raises(VPCPMError, match="--task") as info:
        narrow(check_spec({"tasks": [TASK]}), ["y" * 10**6])
    assert len(str(info.value)) < 1200


# ---------------------------------------------------------------------------------------------- 3. typos
@pytest.mark.parametrize(("edit", "match"), [
    ({"objectives": ["vpcmp"]}, r"objectives.*'vpcmp'.*vpcpm"),
    ({"objectives": ["vpcpm", "scratch"]}, r"objectives.*'scratch'"),
    ({"transfer": {"walker-walk": ["walker-stand"]}}, r"transfer.*'walker-walk'.*tasks"),
])
def test_a_typo_in_the_spec_fails_before_ray(edit, match, tmp_path, no_ray):
    spec = {**scratch_spec(encoder=["pretrained"]), **edit}
    with pytest.raises(VPCPMError, match=match):
        check_jobs(check_spec(spec))
    refused_before_ray(spec, tmp_path / "root", match)


@pytest.mark.parametrize("seed", [datetime.date(2001, 12, 14), 1.5, True, False, -1, 2**32, "0", None, [0],
                                  datetime.datetime(1979, 5, 27, 7, 32, tzinfo=datetime.timezone.utc)])
def test_a_seed_is_a_non_negative_integer(seed, tmp_path, no_ray):
    spec = scratch_spec(seed=[0, seed])
    with pytest.raises(VPCPMError, match=r"train\.grid\.seed .*integers from 0 to 2\*\*32 - 1.*got "):
        check_spec(spec)
    refused_before_ray(spec, tmp_path / "root", r"train\.grid\.seed")


@pytest.mark.parametrize(("name", "text", "shown"), [
    ("spec.yaml", "tasks: [cartpole-swingup]\ntrain: {grid: {encoder: [scratch], seed: [0, 2001-12-14]}}\n",
     r"datetime\.date\(2001, 12, 14\)"),
    ("spec.yaml", "tasks: [cartpole-swingup]\ntrain: {grid: {encoder: [scratch], seed: [1.5]}}\n", "1.5"),
    ("spec.yaml", "tasks: [cartpole-swingup]\ntrain: {grid: {encoder: [scratch], seed: [true]}}\n", "True"),
    ("spec.toml", 'tasks = ["cartpole-swingup"]\n[train.grid]\nencoder = ["scratch"]\nseed = [1979-05-27T07:32:00Z]\n',
     r"datetime\.datetime\(1979"),
])
def test_a_seed_typo_in_a_file_fails_on_loading(name, text, shown, tmp_path):
    (tmp_path / name).write_text(text)
    with pytest.raises(VPCPMError, match=rf"{name.replace('.', '[.]')}: train\.grid\.seed .*got {shown}"):
        load_spec(tmp_path / name)


def test_the_sweep_command_refuses_a_negative_seed(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from sb3_vpcpm.cli import main

    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(scratch_spec()))
    calls = []
    monkeypatch.setattr(sweep, "run_sweep", lambda *args, **kwargs: calls.append(args) or {})
    for seeds in ("-1", "0,-1", "0,4294967296"):
        result = CliRunner().invoke(main, ["sweep", str(path), "--seeds", seeds])
        assert result.exit_code == 1, result.output
        assert "--seeds" in result.output and "integers from 0 to 2**32 - 1" in result.output, result.output
    assert calls == [], "a refused command runs nothing"


def test_narrowing_to_some_tasks_keeps_their_transfers():
    # a transfer source must be one of the spec's tasks: --task drops the other tasks' transfers with them
    spec = narrow(load_spec(SPECS / "table3-cpu.yaml"), ["walker-walk"])
    assert spec["tasks"] == ["walker-walk"] and spec["transfer"] == {"walker-walk": ["walker-stand"]}
    check_jobs(spec)
    assert {job.args["task"] for job in plan(spec) if job.stage == "train"} == {"walker-stand"}


# ---------------------------------------------------------------------------------------------- 4. grid size
def test_a_million_seeds_are_refused_fast(tmp_path, no_ray):
    # 10**6 seeds were planned in 24 s and 1.1 GB, and would all have been submitted
    spec = scratch_spec(seed=list(range(10**6)))
    start = time.perf_counter()
    assert sweep.count_jobs(check_spec(spec)) == 10**6
    with pytest.raises(VPCPMError, match=rf"plans up to 1000000 jobs, more than the limit of {sweep.MAX_JOBS}"):
        plan(spec)
    refused_before_ray(spec, tmp_path / "root", "--max-jobs")
    assert time.perf_counter() - start < 5


def test_the_job_limit_can_be_raised(tmp_path, no_ray):
    spec = scratch_spec(seed=list(range(sweep.MAX_JOBS + 1)))
    limit = sweep.MAX_JOBS
    refused_before_ray(spec, tmp_path / "root", rf"plans up to {limit + 1} jobs, more than the limit of {limit}")
    assert len(plan(spec, max_jobs=sweep.MAX_JOBS + 1)) == sweep.MAX_JOBS + 1
    refused_before_ray(scratch_spec(seed=[0, 1, 2]), tmp_path / "root", "more than the limit of 2", max_jobs=2)
    with pytest.raises(AssertionError, match=r"ray\.init was reached"):  # within the raised limit, the sweep starts
        sweep.run_sweep(spec, tmp_path / "root", max_jobs=sweep.MAX_JOBS + 1, on_update=lambda s: None)


@pytest.mark.parametrize("path", sorted(SPECS.glob("*.yaml")), ids=lambda p: p.stem)
def test_the_count_is_the_shipped_specs_plan(path):
    spec = load_spec(path)
    assert sweep.count_jobs(spec) == len(plan(spec))


def test_the_count_bounds_a_plan_with_shared_runs():
    spec = check_spec({"tasks": [TASK, "cartpole-balance"], "transfer": {TASK: [TASK, "cartpole-balance"]},
                       "train": {"grid": [{"encoder": ["scratch", "pretrained"], "seed": [0, 1]},
                                          {"encoder": ["scratch"], "seed": [1, 2]}]}})
    assert sweep.count_jobs(spec) >= len(plan(spec))


def test_the_sweep_command_passes_max_jobs_on(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from sb3_vpcpm.cli import main

    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(scratch_spec()))
    calls = []
    monkeypatch.setattr(sweep, "run_sweep", lambda spec, root, **kwargs: calls.append(kwargs) or {})
    result = CliRunner().invoke(main, ["sweep", str(path), "--max-jobs", "20000"])
    assert result.exit_code == 0, result.output
    assert calls[0]["max_jobs"] == 20_000
    result = CliRunner().invoke(main, ["sweep", str(path), "--max-jobs", "0"])
    assert result.exit_code == 2 and "--max-jobs" in result.output
