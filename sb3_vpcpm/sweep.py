"""Sweeps on Ray: the paper's tables as one command, on one machine or a cluster (``sb3-vpcpm sweep SPEC``).

A spec (YAML or TOML) is a grid over the four stages, ``collect -> pretrain -> probe -> train``::

    name: table2-cpu
    root: runs/sweeps/table2-cpu          # or --root; a local path or a shared filesystem
    tasks: [cartpole-swingup]
    objectives: [vpcpm]
    collect:  {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
    pretrain: {resources: {num_cpus: 1, num_gpus: 0}, args: {iterations: 2500, batch_size: 128}}
    probe:    {resources: {num_cpus: 1}}
    train:
      resources: {num_cpus: 1}
      grid: {algo: [rad, drq], encoder: [scratch, pretrained], mode: [finetune], seed: [0, 1]}
      args: {env_steps: 20000, eval_freq: 5000}

A spec without a ``train`` section builds encoders only (collect -> pretrain -> probe for every task and
objective). With ``encoders: models/{task}`` (a folder or ``hub:ORG/NAME@REV`` template), the pretrained arms train on
those ready encoders and the sweep has no collect, pretrain or probe jobs (the off-the-shelf agents' spec).

A spec is checked before Ray starts (:func:`check_spec`, :func:`check_size`, :func:`check_jobs`): a typo, a name
that would be a path outside ROOT, a seed that is not one, or a grid of more than :data:`MAX_JOBS` jobs fails at once,
in one line naming the value.

Each job is the package's own job (``collect_dataset``, ``pretrain_encoder``, ``probe_encoder``,
``train_agent``) writing to ``ROOT/<run-id>``: ``data/<task>``, ``encoders/<task>-<objective>``,
``probes/<task>-<objective>.json``, ``runs/<task>-<algo>-<encoder>-<mode>-s<seed>``. A train job on a
pretrained encoder waits for it, an encoder for its dataset (Ray object references carry the order). A job
whose output is complete is skipped, so starting a sweep again runs only what is missing (a finished training
run whose encoder folder now holds other weights is reported as failed instead, see :func:`stale_reason`); a job
whose worker or node dies is retried by Ray and continues from its checkpoint (collection and pretraining resume,
training resumes from its last checkpoint, its ``eval.csv`` trimmed to it). A job that raises is reported as failed and
the others go on.

Why Ray core tasks and not Ray Tune: the sweep is a fixed DAG of long, resumable jobs, not a search. Tasks give
the dependencies (object references), per-stage resources (fractions of CPUs and GPUs) and retries of dead
workers directly; Tune's trial scheduler and its own checkpointing would duplicate what the jobs already do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import numbers
import os
import re
import reprlib
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_vpcpm.errors import InvalidArgumentError, InvalidRecordError, MissingDependencyError
from sb3_vpcpm.fileio import read_bounded, read_record

STAGES = ("collect", "pretrain", "probe", "train")
#: Job arguments that name another job's output (relative to the sweep's root): a job waits for each of them.
UPSTREAM_ARGS = ("data", "encoder")
#: Keys of a spec.
SPEC_KEYS = {"name", "root", "tasks", "objectives", "transfer", "encoders", *STAGES}
STAGE_KEYS = {"resources", "args", "grid"}
TRAIN_GRID = {"algo": ["rad"], "encoder": ["pretrained"], "mode": ["finetune"], "seed": [0]}
RESOURCE_KEYS = {"num_cpus", "num_gpus"}
#: Arguments of each stage's function that the sweep sets itself (a spec's ``args`` cannot).
SWEEP_ARGS = {
    "collect": {"domain", "task", "out", "resume", "progress"},
    "pretrain": {"data", "objective", "out", "log_dir", "resume", "overwrite", "progress", "device"},
    "probe": {"encoder", "data", "device"},
    "train": {"task", "algo", "encoder", "mode", "seed", "label", "out", "resume", "overwrite", "device",
              "progress_bar", "torch_threads"},
}
#: How long a finished sweep waits between two refreshes of the progress table.
REFRESH_S = 1.0
#: The most jobs a sweep plans (:func:`count_jobs`) unless told otherwise (``run_sweep(max_jobs=...)``,
#: ``sb3-vpcpm sweep --max-jobs``): a mistyped grid is refused before it is planned, let alone submitted.
MAX_JOBS = 10_000
#: A name that becomes part of a path under ROOT (a task, transfer target, objective, algorithm, mode, the sweep's
#: ``name``): one folder name, never ``..``, an absolute path or a path with ``/``.
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
NAME_RULE = ("names become folders under ROOT, so they are ASCII letters, digits, '_', '-' and '.', start with a "
             "letter or digit and have at most 64 characters")
#: Seeds are numpy's (``np.random.seed`` takes 0 to 2**32 - 1); a bool, float or date is not one.
SEED_RANGE = (0, 2**32 - 1)
SEED_RULE = "integers from 0 to 2**32 - 1"
#: How much of a value from the spec an error message shows at most (a spec may be hostile: a YAML alias bomb
#: expands to gigabytes).
SHOWN_CHARS = 200
#: Largest spec file read (the shipped ones are under 3 KB).
MAX_SPEC_BYTES = 1 << 20
_ALIASES = "sweep specs do not use YAML anchors/aliases (&/*); write the values out"


@dataclasses.dataclass(frozen=True)
class Job:
    """One job of a sweep: a stage, its run id (its folder or file under ROOT), its arguments and upstream jobs."""

    stage: str
    run_id: str
    args: dict[str, Any]
    needs: tuple[str, ...] = ()
    resources: dict[str, float] = dataclasses.field(default_factory=dict)


class _AliasError(InvalidRecordError):
    """A YAML anchor or alias in a sweep spec."""


def _import(name: str) -> Any:
    """``import name`` of the ``sweep`` extra (ray, pyyaml), or the one line that says how to install it."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise MissingDependencyError(f"sb3-vpcpm sweep needs {name} ({exc}): pip install 'sb3-vpcpm[sweep]'") from exc


def _spec_loader() -> type:
    """``yaml.SafeLoader`` without anchors and aliases: nested aliases (a "billion laughs") expand a few hundred
    bytes into gigabytes, and a spec has no need of them."""
    yaml = _import("yaml")

    class SpecLoader(yaml.SafeLoader):
        def compose_node(self, parent: Any, index: Any) -> Any:
            event = self.peek_event()
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                mark = event.start_mark
                raise _AliasError(f"{_ALIASES} (line {mark.line + 1}, column {mark.column + 1}).")
            return super().compose_node(parent, index)

    return SpecLoader


def load_spec(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a sweep spec (``.yaml``/``.yml`` with a ``yaml.SafeLoader`` that refuses anchors and aliases, or
    ``.toml``) and check it (:func:`check_spec`)."""
    path = Path(path)
    try:
        text = read_bounded(path, MAX_SPEC_BYTES, "a sweep spec").decode()
    except UnicodeDecodeError:
        raise InvalidRecordError(f"{path} is not UTF-8 text: a sweep spec is YAML or TOML.") from None
    if path.suffix in (".yaml", ".yml"):
        yaml = _import("yaml")

        try:
            spec = yaml.load(text, Loader=_spec_loader())  # a SafeLoader
        except _AliasError as exc:
            raise InvalidRecordError(f"{path}: {exc}") from None
        except (yaml.YAMLError, ValueError) as exc:  # ValueError: a value YAML cannot build, such as 2001-13-45
            raise InvalidRecordError(f"{path} is not valid YAML: {' '.join(str(exc).split())}") from None
    elif path.suffix == ".toml":
        import tomllib

        try:
            spec = tomllib.loads(text)
        except ValueError as exc:  # tomllib.TOMLDecodeError, or a value it cannot build
            raise InvalidRecordError(f"{path} is not valid TOML: {exc}") from None
    else:
        raise InvalidRecordError(f"{path}: a sweep spec is .yaml, .yml or .toml, got {_show(path.suffix)}.")
    return check_spec(spec, str(path))


def _stage_function(stage: str) -> Callable[..., Any]:
    """What a job of ``stage`` calls, whose keywords its spec ``args`` are."""
    if stage == "collect":
        from sb3_vpcpm.pretraining.collect import collect_dataset

        return collect_dataset
    if stage == "pretrain":  # pretrain_encoder passes its other keywords on to the trainer
        from sb3_vpcpm.pretraining.trainer import VPCPMPretrainer

        return VPCPMPretrainer
    if stage == "probe":
        from sb3_vpcpm.pretraining.probe import probe_encoder

        return probe_encoder
    from sb3_vpcpm.training import train_agent

    return train_agent


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 3, 8, 8, 8
_REPR.maxset = _REPR.maxfrozenset = _REPR.maxdeque = _REPR.maxarray = 8
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 100, 100, 40


def _show(value: Any) -> str:
    """A value from the spec as an error message shows it: its repr, cut short (nested lists to a few levels and
    items, strings to 100 characters, all to :data:`SHOWN_CHARS`), so that a hostile spec cannot make the message
    itself the work (the shared lists of a YAML alias bomb repr to gigabytes)."""
    try:
        text = _REPR.repr(value)
    except Exception:  # an int of more digits than Python prints, an object whose repr fails
        text = f"<a {type(value).__name__}>"
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _keys(keys: Any) -> str:
    """Mapping keys (of any types a YAML key may have) for a message, sorted and cut short (the first hundred)."""
    return _show(sorted(itertools.islice(keys, 100), key=_show))


def _is_name(value: Any) -> bool:
    return isinstance(value, str) and NAME.fullmatch(value) is not None


def _is_seed(value: Any) -> bool:
    return (isinstance(value, numbers.Integral) and not isinstance(value, bool)
            and SEED_RANGE[0] <= value <= SEED_RANGE[1])


def _check_name(value: Any, where: str, what: str, source: str) -> None:
    """Refuse a value that is not a plain name (:data:`NAME`), saying where it is and what it should be."""
    if not _is_name(value):
        raise InvalidRecordError(f"{source}: {where} {_show(value)} is not {what}; {NAME_RULE}.")


def _seed_error(seed: Any, where: str) -> InvalidRecordError:
    kind = "" if type(seed) is int else f" (a {type(seed).__name__})"
    return InvalidRecordError(f"{where} values are {SEED_RULE} (numpy's seeds), got {_show(seed)}{kind}.")


def check_jobs(spec: dict[str, Any], source: str = "spec") -> None:
    """What :func:`check_spec` leaves to the package (it imports the jobs' modules), checked before any job starts:
    the task and transfer names (:func:`sb3_vpcpm.envs.parse_task`), the objectives (registered in
    :data:`sb3_vpcpm.pretraining.objectives.OBJECTIVES`), the grid's algorithms and modes, and each stage's
    ``args`` against the keywords of the function it calls (their values each job checks as it starts)."""
    import inspect

    from sb3_vpcpm.envs import parse_task
    from sb3_vpcpm.pretraining.objectives import OBJECTIVES
    from sb3_vpcpm.run_format import MODES
    from sb3_vpcpm.settings import ALGOS

    for task in dict.fromkeys([*spec["tasks"], *itertools.chain.from_iterable((spec.get("transfer") or {}).values())]):
        try:
            parse_task(task)
        except ValueError as exc:
            raise InvalidRecordError(f"{source}: {exc}") from None
    for objective in spec.get("objectives") or ["vpcpm"]:
        if objective not in OBJECTIVES:
            raise InvalidRecordError(f"{source}: objectives entry {_show(objective)} is not a registered pretraining "
                             f"objective; they are {', '.join(OBJECTIVES)}.")
    for grid in _grids(spec):
        for key, valid in (("algo", ALGOS), ("mode", MODES)):
            bad = [value for value in grid[key] if value not in valid]
            if bad:
                raise InvalidRecordError(f"{source}: train.grid.{key} values are {', '.join(valid)}, got {_show(bad)}.")
    for stage in STAGES:
        args = (spec.get(stage) or {}).get("args") or {}
        if not isinstance(args, dict):
            raise InvalidRecordError(f"{source}: {stage}.args is a mapping of keyword arguments, got {_show(args)}.")
        function = _stage_function(stage)
        takes = sorted(set(inspect.signature(function).parameters) - SWEEP_ARGS[stage] - {"self"})
        unknown = set(args) - set(takes)
        if unknown:
            raise InvalidRecordError(
                f"{source}: {stage}.args has {_keys(unknown)}, which {function.__name__} does not take "
                f"or the sweep sets itself; it takes {takes}.")


def check_spec(spec: Any, source: str = "spec") -> dict[str, Any]:
    """Refuse unknown keys and malformed values, naming them (at most :data:`SHOWN_CHARS` of each), before anything
    is planned: every name that becomes part of a path under ROOT (tasks, transfer sources and targets, objectives,
    the grid's algorithms and modes, ``name``) is a plain name (:data:`NAME`), the seeds are integers from 0 to
    2**32 - 1 (not bools, floats or dates), and a transfer source is one of the spec's tasks.

    :param spec: the spec, as :func:`load_spec` reads it
    :param source: what the messages call it (the spec's file)
    :return: the spec
    :raises ValueError: in one line, naming the bad key or value and what is expected
    """
    if not isinstance(spec, dict):
        raise InvalidRecordError(f"{source} must be a mapping of {sorted(SPEC_KEYS)}, got {_show(spec)}.")
    unknown = set(spec) - SPEC_KEYS
    if unknown:
        raise InvalidRecordError(f"{source}: unknown keys {_keys(unknown)}; a spec has {sorted(SPEC_KEYS)}.")
    if spec.get("name") is not None:
        _check_name(spec["name"], "name", "a plain name (the default root is runs/sweeps/NAME)", source)
    if spec.get("root") is not None and not (isinstance(spec["root"], str) and spec["root"]):
        raise InvalidRecordError(f"{source}: 'root' is a folder (a local path or a shared filesystem), got "
                         f"{_show(spec['root'])}.")
    tasks = spec.get("tasks")
    if not tasks or not isinstance(tasks, list):
        raise InvalidRecordError(
            f"{source}: 'tasks' must be a non-empty list of DOMAIN-TASK names, got {_show(tasks)}.")
    for task in tasks:
        _check_name(task, "tasks entry", "a DOMAIN-TASK name such as cartpole-swingup", source)
    objectives = spec.get("objectives")
    if objectives is not None and not isinstance(objectives, list):
        raise InvalidRecordError(f"{source}: 'objectives' is a list of pretraining objectives such as [vpcpm], got "
                         f"{_show(objectives)}.")
    for objective in objectives or []:
        _check_name(objective, "objectives entry", "the name of a pretraining objective such as vpcpm", source)
    for stage in STAGES:
        section = spec.get(stage) or {}
        if not isinstance(section, dict):
            raise InvalidRecordError(
                f"{source}: '{stage}' is a mapping with {sorted(STAGE_KEYS)}, got {_show(section)}.")
        if set(section) - STAGE_KEYS:
            raise InvalidRecordError(
                f"{source}: '{stage}' has unknown keys {_keys(set(section) - STAGE_KEYS)}; it may have "
                f"{sorted(STAGE_KEYS)}.")
        resources = section.get("resources") or {}
        if not isinstance(resources, dict) or set(resources) - RESOURCE_KEYS or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
                for v in resources.values()):
            raise InvalidRecordError(
                f"{source}: {stage}.resources may have num_cpus and num_gpus (non-negative numbers, "
                f"fractions allowed), got {_show(resources)}.")
        if section.get("grid") and stage != "train":
            raise InvalidRecordError(f"{source}: only 'train' has a grid (the others run once per task or objective).")
    for grid in _grids(spec):
        if not isinstance(grid, dict) or set(grid) - set(TRAIN_GRID) or not all(isinstance(v, list) and v
                                                                                for v in grid.values()):
            raise InvalidRecordError(
                f"{source}: train.grid has non-empty lists of {sorted(TRAIN_GRID)} (or is a list of "
                f"such grids), got {_show(grid)}.")
        for key in ("algo", "mode"):
            for value in grid[key]:
                _check_name(value, f"train.grid.{key} value", f"a{'n algorithm' if key == 'algo' else ' mode'}", source)
        for encoder in grid["encoder"]:
            if encoder not in ("scratch", "pretrained"):
                raise InvalidRecordError(f"{source}: train.grid.encoder values are 'scratch' or 'pretrained', got "
                                 f"{_show(encoder)}.")
        for seed in grid["seed"]:
            if not _is_seed(seed):
                raise InvalidRecordError(f"{source}: {_seed_error(seed, 'train.grid.seed')}")
    transfer = spec.get("transfer") or {}
    if not isinstance(transfer, dict) or not all(isinstance(v, list) and v for v in transfer.values()):
        raise InvalidRecordError(
            f"{source}: 'transfer' maps a pretraining task to the non-empty list of tasks its encoder "
            f"trains on, got {_show(transfer)}.")
    for origin, targets in transfer.items():
        _check_name(origin, "transfer source", "a DOMAIN-TASK name such as cartpole-swingup", source)
        if origin not in tasks:
            raise InvalidRecordError(f"{source}: transfer source {_show(origin)} is not one of the spec's tasks "
                             f"{_show(tasks)}; add it to 'tasks' (its encoder is pretrained there) or remove it.")
        for target in targets:
            _check_name(target, f"transfer target (of {origin})", "a DOMAIN-TASK name such as cartpole-balance",
                        source)
    encoders = spec.get("encoders")
    if encoders is not None:
        if not isinstance(encoders, str) or "{task}" not in encoders:
            raise InvalidRecordError(f"{source}: 'encoders' is a folder or hub spec template with {{task}}, e.g. "
                             f"'models/{{task}}', got {_show(encoders)}.")
        try:
            encoders.format(task="x")
        except (KeyError, IndexError, ValueError):
            raise InvalidRecordError(f"{source}: 'encoders' may hold {{task}} and no other braces, got "
                             f"{_show(encoders)}.") from None
        if len(spec.get("objectives") or ["vpcpm"]) != 1 or any(spec.get(stage) for stage in STAGES[:3]):
            raise InvalidRecordError(
                f"{source}: with 'encoders' (ready encoders) a spec has one objective (the label its "
                "runs get) and no collect, pretrain or probe sections.")
        if "render_profile" not in ((spec.get("train") or {}).get("args") or {}):
            raise InvalidRecordError(
                f"{source}: with 'encoders', set train.args.render_profile (the encoders' profile), so "
                "that the scratch arms render the same pixels as the pretrained ones.")
    return spec


def narrow(spec: dict[str, Any], tasks: list[str] | None = None, seeds: list[int] | None = None) -> dict[str, Any]:
    """The spec for some of its tasks and other seeds (``sb3-vpcpm sweep --task ... --seeds ...``).

    :param spec: a checked spec
    :param tasks: keep only these of its tasks (and their ``transfer`` entries); None or empty keeps all
    :param seeds: train these seeds instead of the grid's (integers from 0 to 2**32 - 1)
    """
    spec = dict(spec)
    if tasks:
        unknown = [task for task in dict.fromkeys(tasks) if task not in spec["tasks"]]
        if unknown:
            raise InvalidArgumentError(f"--task {_show(sorted(unknown, key=str))} is not in the spec's tasks "
                             f"{_show(spec['tasks'])}.")
        spec["tasks"] = [task for task in spec["tasks"] if task in tasks]
        if spec.get("transfer"):  # a transfer source is one of the tasks: the others' transfers go with them
            spec["transfer"] = {origin: targets for origin, targets in spec["transfer"].items()
                                if origin in spec["tasks"]}
    for seed in seeds or []:
        if not _is_seed(seed):
            raise _seed_error(seed, "--seeds")
    if seeds and "train" in spec:
        train = dict(spec.get("train") or {})
        train["grid"] = [{**grid, "seed": list(seeds)} for grid in _grids(spec)]
        spec["train"] = train
    return check_spec(spec)


def _grids(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The train grids of a spec, each completed with :data:`TRAIN_GRID`'s defaults (a list is their union); none
    for a spec without a ``train`` section (it builds encoders only)."""
    if "train" not in spec:
        return []
    grid = (spec.get("train") or {}).get("grid") or {}
    return [{**TRAIN_GRID, **g} if isinstance(g, dict) else g for g in (grid if isinstance(grid, list) else [grid])]


def count_jobs(spec: dict[str, Any]) -> int:
    """How many jobs :func:`plan` makes of a checked spec, counted from the grid's sizes without planning them.

    Per task: a collect job and a pretrain and a probe job per objective when encoders are built; per target (the
    task, or its ``transfer`` targets), a train run per value of each grid's algo x mode x seed, times the
    objectives for ``encoder: pretrained`` and once for ``scratch``. A run that two overlapping grids, or a task
    and a transfer target, both reach is planned once but counted each time, so the count bounds the plan (and is
    exact for a spec without such overlaps, such as the shipped ones)."""
    objectives = len(dict.fromkeys(spec.get("objectives") or ["vpcpm"]))
    grids = {tuple(tuple(dict.fromkeys(grid[key])) for key in TRAIN_GRID): None for grid in _grids(spec)}
    pretrained = not grids or any("pretrained" in encoders for _, encoders, _, _ in grids)
    per_target = sum(len(algos) * len(modes) * len(seeds) * sum(objectives if e == "pretrained" else 1
                                                                for e in encoders)
                     for algos, encoders, modes, seeds in grids)
    transfer = spec.get("transfer") or {}
    encoder_jobs = 1 + 2 * objectives if pretrained and not spec.get("encoders") else 0
    return sum(encoder_jobs + len(dict.fromkeys(transfer.get(task, [task]))) * per_target
               for task in dict.fromkeys(spec["tasks"]))


def check_size(spec: dict[str, Any], max_jobs: int | None = MAX_JOBS, source: str = "spec") -> int:
    """Refuse a checked spec that plans more than ``max_jobs`` jobs (:func:`count_jobs`), before it is planned.

    :param spec: a checked spec
    :param max_jobs: the limit (default :data:`MAX_JOBS`); None for none
    :param source: what the message calls the spec
    :return: the count
    """
    count = count_jobs(spec)
    if max_jobs is not None and count > max_jobs:
        raise InvalidArgumentError(f"{source} plans up to {count} jobs, more than the limit of {max_jobs}: narrow it "
                         "(fewer tasks, objectives or grid values; --task, --seeds) or, if it is meant, raise the "
                         "limit (--max-jobs N, run_sweep(max_jobs=N)).")
    return count


def plan(spec: dict[str, Any], max_jobs: int | None = MAX_JOBS) -> list[Job]:
    """Every job of a checked spec (:func:`check_spec`), upstream jobs first.

    :param spec: the spec
    :param max_jobs: refuse a spec of more jobs than this (counted before planning, :func:`check_size`); None for
        no limit
    """
    check_size(spec, max_jobs)
    sections = {stage: spec.get(stage) or {} for stage in STAGES}
    objectives = spec.get("objectives") or ["vpcpm"]
    grids = _grids(spec)
    transfer = spec.get("transfer") or {}
    jobs: list[Job] = []

    planned: dict[str, Job] = {}
    collect_args = sections["collect"].get("args") or {}

    def job(stage: str, run_id: str, args: dict[str, Any]) -> Job:
        # A job waits for every job whose output it reads (a probe for its encoder and its dataset).
        needs = tuple(args[key] for key in UPSTREAM_ARGS if args.get(key) in planned)
        merged = {**(sections[stage].get("args") or {}), **args}
        if stage == "train" and "render_profile" in collect_args:
            # every arm renders like the pretraining data (a scratch run would otherwise render train's default)
            merged.setdefault("render_profile", collect_args["render_profile"])
        made = Job(stage, run_id, merged, needs, dict(sections[stage].get("resources") or {}))
        if run_id in planned:  # the same run reached twice (a scratch run on a task that is also a transfer target)
            if planned[run_id] != made:
                raise InvalidRecordError(
                    f"The spec plans {run_id} twice, as different jobs ({_show(planned[run_id].args)} "
                    f"and {_show(made.args)}); give its tasks and transfer targets distinct names.")
            return made
        planned[run_id] = made
        jobs.append(made)
        return made

    # encoders are built for pretrained arms, or as the whole sweep when there is no train section
    pretrained = not grids or any(e == "pretrained" for grid in grids for e in grid["encoder"])
    ready = spec.get("encoders")
    for task in spec["tasks"]:
        if pretrained and not ready:
            data = job("collect", f"data/{task}", {"task": task})
            for objective in objectives:
                encoder = job("pretrain", f"encoders/{task}-{objective}", {"objective": objective, "data": data.run_id})
                job("probe", f"probes/{task}-{objective}.json", {"encoder": encoder.run_id, "data": data.run_id})
        combos = dict.fromkeys(combo for grid in grids for combo in itertools.product(
            grid["algo"], grid["encoder"], grid["mode"], grid["seed"]))
        for target in transfer.get(task, [task]):
            for algo, init, mode, seed in combos:
                for objective in (objectives if init == "pretrained" else ["scratch"]):
                    name = objective if init == "pretrained" else "scratch"
                    source = (None if init != "pretrained" else f"encoders/{task}-{objective}" if not ready
                              else _ready_encoder(ready, task))
                    transferred = target != task and source is not None
                    label = ("random (control)" if source is None and mode == "frozen" else name) + (
                        f" (from {task})" if transferred else "")
                    origin = f"-from-{task}" if transferred else ""
                    job("train", f"runs/{target}-{algo}-{name}{origin}-{mode}-s{seed}",
                        {"task": target, "algo": algo, "encoder": source, "mode": mode, "seed": seed,
                         "label": f"{algo.upper()} {mode} {label}"})
    return jobs


def _ready_encoder(template: str, task: str) -> str:
    """A ready encoder of the spec's ``encoders`` template: a hub spec as it is, a folder made absolute against the
    directory the sweep starts in (a run id is relative to ROOT; a ready encoder is not; on a cluster the folder
    must exist on every node, or use a hub spec)."""
    name = template.format(task=task)
    return name if name.startswith("hub:") else str(Path(name).absolute())


def check_inside(root: Path, jobs: list[Job]) -> None:
    """Refuse a plan with a job whose folder (or file) is not inside ``root``: :func:`check_spec` lets only plain
    names into run ids, and this is the defence in depth, before anything is written or submitted. The paths are
    compared as written (normalised, not resolved): a link that the user put inside ROOT is theirs to follow."""
    top = Path(os.path.normpath(root))
    for job in jobs:
        out = Path(os.path.normpath(top / job.run_id))
        if top not in out.parents:
            raise InvalidRecordError(
                f"The sweep plans {job.stage} job {_show(job.run_id)} outside its root {top}; refusing "
                "the sweep before anything is submitted (its run ids are paths under ROOT: check the "
                "spec's names).")


# ---------------------------------------------------------------------------------------------- one job
def pid_file(root: Path, job: Job) -> Path:
    """Where a running job records its worker's process id (the live table's "running"; for whoever must stop
    one)."""
    return root / ".workers" / (job.run_id.replace("/", "--") + ".pid")


def is_done(job: Job, root: Path) -> bool:
    """Whether a job's output is complete (then starting the sweep again skips it)."""
    out = root / job.run_id
    if job.stage == "collect":
        from sb3_vpcpm.pretraining.dataset import MAX_MANIFEST_BYTES

        try:
            return read_record(out / "manifest.json", MAX_MANIFEST_BYTES).get("status") == "complete"
        except (OSError, ValueError, AttributeError):
            return False
    if job.stage == "pretrain":
        return (out / "config.json").is_file()
    if job.stage == "probe":
        return out.is_file()
    return (out / "agent" / "config.json").is_file()


def stale_reason(job: Job, root: Path) -> str | None:
    """Why a finished training run is no longer its job's output (None when it is): it ran with other settings
    than the job asks for (a default of the package changed since, as RAD's output activation did), or the encoder
    artifact the job names (a ready folder such as ``models/{task}``, or the sweep's own pretraining output) now
    holds other weights than the run was trained with, as after a rebuilt encoder is shipped in its place. Such a
    run is neither skipped as done nor trained over: the sweep reports the job as failed, saying what to do."""
    from sb3_vpcpm.artifacts import read_encoder_config
    from sb3_vpcpm.run_format import read_run_record

    changed = _settings_change(job, root)
    if changed:
        return changed
    encoder = job.args.get("encoder") if job.stage == "train" else None
    if encoder is None or str(encoder).startswith("hub:"):  # no encoder, or a hub spec (pinned by the run itself)
        return None
    folder = Path(encoder) if Path(encoder).is_absolute() else root / encoder
    try:
        recorded = read_run_record(root / job.run_id).encoder_weights_sha256
        current = read_encoder_config(folder)["weights_sha256"]
    except (OSError, ValueError, KeyError, AttributeError):
        return None  # nothing to compare: the run's own checks decide when it resumes
    if recorded is None or recorded == current:
        return None
    return (f"{job.run_id} was trained with encoder weights {recorded[:12]}..., but {folder} now holds "
            f"{current[:12]}...: move the finished run away (or start the sweep in another --root) to train it on "
            "the new encoder")


def _settings_change(job: Job, root: Path) -> str | None:
    """What a finished training run's recorded settings have that its job's do not (None: the same run)."""
    if job.stage != "train":
        return None
    from sb3_vpcpm.run_format import read_run_record
    from sb3_vpcpm.training import recorded_settings, run_settings

    try:
        record = read_run_record(root / job.run_id)
        if record.settings is None:  # a record of sb3_vpcpm 0.1 (algo_kwargs): its resume checks decide
            return None
        before = recorded_settings(dict(record.settings), "run.json settings")
        asked = run_settings(job.args["task"], job.args.get("algo", "rad"), job.args.get("algo_overrides"),
                             job.args.get("policy_overrides")).to_dict()
    except (OSError, ValueError, KeyError, TypeError):
        return None  # nothing to compare: the run's own checks decide when it resumes
    differ = sorted(key for key in asked if before.get(key) != asked[key])
    if not differ:
        return None
    shown = "; ".join(f"{key} {before.get(key)!r}, now {asked[key]!r}" for key in differ[:3])
    return (f"{job.run_id} ran with other settings than this sweep asks for ({shown}): move the finished run away "
            "(or start the sweep in another --root) to train it with these")


def run_job(job: Job, root: str, threads: int, device: str, *upstream: Any) -> dict[str, Any]:
    """Run (or continue) one job in this process; what a Ray worker executes (``upstream``: the results of the
    jobs it waits for, which Ray hands over once they are done)."""
    import torch as th

    from sb3_vpcpm.fileio import atomic_write_text, exclusive

    th.set_num_threads(max(1, threads))
    root_path = Path(root)
    out = root_path / job.run_id
    # The folder the job writes, locked before anything is decided from what is in it (done, resume, overwrite):
    # a second sweep on this root then fails this job at once instead of deciding from a half-written folder.
    writes = {"collect": out, "pretrain": out.with_name(out.name + ".train"), "train": out}.get(job.stage)
    with exclusive(writes, job.stage) if writes is not None else contextlib.nullcontext():
        if is_done(job, root_path):
            return {"run_id": job.run_id, "status": "skipped"}
        out.parent.mkdir(parents=True, exist_ok=True)
        pid_file(root_path, job).parent.mkdir(parents=True, exist_ok=True)
        pid_file(root_path, job).write_text(str(os.getpid()))
        start = time.perf_counter()
        args = dict(job.args)
        if job.stage == "collect":
            from sb3_vpcpm.envs import parse_task
            from sb3_vpcpm.pretraining.collect import collect_dataset

            domain, task = parse_task(args.pop("task"))
            collect_dataset(domain, task, out, resume=out.exists(), progress=False, **args)
        elif job.stage == "pretrain":
            from sb3_vpcpm.pretraining.trainer import pretrain_encoder

            log_dir = out.with_name(out.name + ".train")
            pretrain_encoder(root_path / args.pop("data"), out, args.pop("objective"), log_dir=log_dir,
                             resume=(log_dir / "checkpoint.json").is_file(), overwrite=True, progress=False,
                             device=device, **args)
        elif job.stage == "probe":
            from sb3_vpcpm.pretraining.probe import probe_encoder

            result = probe_encoder(root_path / args.pop("encoder"), root_path / args.pop("data"), device=device, **args)
            atomic_write_text(out, json.dumps(result.to_dict(), indent=2, allow_nan=False) + "\n")
        else:
            from sb3_vpcpm.training import CHECKPOINT_DIR, is_run_folder, train_agent

            if args.get("encoder") is not None and not args["encoder"].startswith("hub:"):
                args["encoder"] = str(root_path / args["encoder"])  # a run id; a ready encoder's path is absolute
            resume = (out / CHECKPOINT_DIR / "config.json").is_file()
            # A run killed before its first checkpoint starts again (only what the run wrote is deleted).
            overwrite = not resume and is_run_folder(out)
            extend = bool(args.pop("extend", False)) and resume  # a spec's extend carries on runs that have begun
            train_agent(out=out, resume=resume, overwrite=overwrite, extend=extend, device=device, progress_bar=False,
                        torch_threads=max(1, threads), **args)
        return {"run_id": job.run_id, "status": "done", "seconds": time.perf_counter() - start}


# ---------------------------------------------------------------------------------------------- the sweep
def run_sweep(spec: dict[str, Any], root: str | os.PathLike[str] | None = None, *, address: str | None = None,
              max_retries: int = 3, report: bool = True, on_update: Callable[[dict[str, str]], None] | None = None,
              max_jobs: int | None = MAX_JOBS) -> dict[str, str]:
    """Run every job of a spec on Ray; return each run id's final status (``done``, ``skipped``, ``failed: ...``).

    :param spec: the spec (see :func:`load_spec`)
    :param root: where runs go (default the spec's ``root``)
    :param address: a Ray cluster to join (``"auto"``, ``"ray://HOST:10001"``); None starts a local Ray on this
        machine's cores (or uses the one this process already started)
    :param max_retries: retries of a job whose worker or node died
    :param report: at the end, write ``ROOT/report`` (``sb3-vpcpm report`` over ``ROOT/runs``) and the probes' table
    :param on_update: called with the statuses whenever one changes (default: a live table on stderr)
    :param max_jobs: refuse a spec of more jobs than this (default :data:`MAX_JOBS`; None for no limit)
    :raises ValueError: before Ray starts and before anything is written, for a spec :func:`check_spec`,
        :func:`check_size` or :func:`check_jobs` refuses, or a plan with a job outside ROOT
    :raises ~sb3_vpcpm.errors.MissingDependencyError: without the ``sweep`` extra
    """
    ray = _import("ray")

    check_spec(spec)
    check_size(spec, max_jobs)  # counted from the grid, before it is planned (a million seeds are refused at once)
    check_jobs(spec)  # a typo fails here, not in a job after hours of the jobs before it
    jobs = plan(spec, max_jobs=None)  # its size checked above
    root = Path(root or spec.get("root") or f"runs/sweeps/{spec.get('name', 'sweep')}").absolute()
    check_inside(root, jobs)
    root.mkdir(parents=True, exist_ok=True)
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    # max_calls=1: each job in a fresh worker process, which imports the package as it is when the job starts (a
    # reused worker would run a later job with the code it imported for an earlier one, an edit since unseen)
    remote = ray.remote(max_calls=1)(run_job)
    for job in jobs:  # what an earlier start left: a job is running once its worker writes its file again
        pid_file(root, job).unlink(missing_ok=True)
    status = {job.run_id: "pending" for job in jobs}
    refs: dict[str, Any] = {}
    stage_of: dict[Any, Job] = {}
    for job in jobs:
        if is_done(job, root):
            reason = stale_reason(job, root)
            status[job.run_id] = f"failed: {reason}" if reason else "skipped"
            continue
        cpus = float(job.resources.get("num_cpus", 1))
        gpus = float(job.resources.get("num_gpus", 0))
        upstream = [refs[need] for need in job.needs if need in refs]
        # Upstream references as arguments: Ray starts the job once they are done (and fails it if one failed).
        ref = remote.options(num_cpus=cpus, num_gpus=gpus, max_retries=max_retries, name=job.run_id).remote(
            job, str(root), int(cpus) or 1, "cuda" if gpus else "cpu", *upstream)
        refs[job.run_id], stage_of[ref] = ref, job
    show = on_update or _ProgressTable(len(jobs)).show
    pending = list(stage_of)
    show(status)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=REFRESH_S)
        for ref in ready:
            job = stage_of[ref]
            try:
                status[job.run_id] = ray.get(ref)["status"]
            except Exception as exc:  # an exception of the job itself, or of an upstream job it waited for
                status[job.run_id] = f"failed: {_cause(exc)}"
        running = {job.run_id for ref, job in stage_of.items() if ref in pending and _started(job, root)}
        for run_id in running:
            if status[run_id] == "pending":
                status[run_id] = "running"
        show(status)
    if report:
        write_report(root)
    return status


def _started(job: Job, root: Path) -> bool:
    return pid_file(root, job).is_file()


def _cause(exc: BaseException) -> str:
    text = str(getattr(exc, "cause", None) or exc).strip().splitlines()
    return (text[-1] if text else type(exc).__name__)[:300]


STATES = ("done", "skipped", "running", "pending", "failed")


class _ProgressTable:
    """The sweep's state by stage (done, skipped, running, pending, failed): a live table (rich) on a terminal,
    a line at each change otherwise (a log file, CI)."""

    def __init__(self, total: int) -> None:
        self.total, self._last = total, None
        self._reported: set[str] = set()
        self._live = None
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.live import Live

            self._live = Live(console=Console(stderr=True), auto_refresh=False)
            self._live.start()

    def show(self, status: dict[str, str]) -> None:
        counts = {stage: {state: 0 for state in STATES} for stage in STAGES}
        for run_id, state in status.items():
            counts[_stage(run_id)][state.split(":")[0]] += 1
        key = tuple(tuple(c.values()) for c in counts.values())
        if key == self._last:
            return
        self._last = key
        failed = {run_id: state for run_id, state in status.items() if state.startswith("failed")}
        if self._live is not None:
            from rich.table import Table

            table = Table(title=f"sweep ({self.total} jobs)")
            for column in ("stage", *STATES):
                table.add_column(column)
            for stage, row in counts.items():
                table.add_row(stage, *(str(n) for n in row.values()))
            self._live.update(table, refresh=True)
            if all(s.split(":")[0] in ("done", "skipped", "failed") for s in status.values()):
                self._live.stop()
        else:
            total = {state: sum(c[state] for c in counts.values()) for state in STATES}
            print("sweep: " + ", ".join(f"{n} {state}" for state, n in total.items()) + f" (of {self.total})",
                  file=sys.stderr, flush=True)
        for run_id, state in failed.items():
            if run_id not in self._reported:
                self._reported.add(run_id)
                print(f"  {run_id}: {state}", file=sys.stderr, flush=True)


def _stage(run_id: str) -> str:
    return {"data": "collect", "encoders": "pretrain", "probes": "probe"}.get(run_id.split("/")[0], "train")


def write_report(root: Path) -> Path | None:
    """``ROOT/report``: the runs' table and curves (``sb3-vpcpm report``) and the probes' table."""
    from sb3_vpcpm.fileio import atomic_write_text
    from sb3_vpcpm.report import build_report

    out = root / "report"
    out.mkdir(parents=True, exist_ok=True)
    probes = sorted((root / "probes").glob("*.json")) if (root / "probes").is_dir() else []
    if probes:
        rows = ["| encoder | probe R^2 (mean) | random encoder |", "|---|---|---|"]
        for path in probes:
            record = read_record(path)
            random = record.get("random_r2_mean")
            rows.append(f"| {path.stem} | {record['r2_mean']:.3f} | {'–' if random is None else f'{random:.3f}'} |")
        atomic_write_text(out / "probes.md", "# Probes\n\n" + "\n".join(rows) + "\n")
    if (root / "runs").is_dir() and list((root / "runs").rglob("eval.csv")):
        return build_report([root / "runs"], out)[0]
    return None
