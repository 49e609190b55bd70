"""Ship rebuilt encoders that beat the shipped ones on the probe, and keep the before/after table in models/README.md.

    python scripts/promote_encoders.py runs/sweeps/encoders-cpu runs/sweeps/encoders-cpu-4x [--models models]
        [--reprobe] [--dry-run]

Each argument is a sweep root (its ``encoders/<task>-<objective>`` artifacts, probed in ``probes/<same>.json``,
as ``sb3-vpcpm sweep`` writes them) or one encoder artifact with a probe in its ``config.json`` (``sb3-vpcpm probe
--write-card``) or beside it in ``<artifact>.probe.json`` (a ``scripts/paper_scale.sh`` tar unpacked). Its
shipped counterpart is ``models/<domain>-<task>`` (``-drq`` for shift-augmented ones,
:func:`sb3_vpcpm.cards.shipped_name`). The two probes must be comparable: the same dataset (fingerprint; the
sweep collects the shipped recipe's data again with the same seed), the same held-out episodes and the same
probe settings. Where they are not (the data a seed gives can differ between CPUs: ball_in_cup-catch's did,
cartpole-swingup's did not), nothing is shipped and the script says how
to compare: probe the candidate on the shipped encoder's data, or pass ``--reprobe`` to probe the shipped encoder
on the candidate's data with the candidate's probe settings (its row then says "re-probed"). Every candidate is
checked (weights against their sha256, probe against the weights, re-probes done) and every comparison decided
before any is shipped; a candidate that wins is what later candidates for the same folder are compared with.

A candidate whose mean probe R^2 is higher replaces the shipped folder: built in a staging folder next to it
with the probe in its config and its card rendered for ``models/``, then swapped in (an interruption leaves the
old folder whole), and its row in the index updated (``scripts/model_card.py``). Either way the comparison is a
row of the "Rebuilds" table in ``models/README.md`` (one per shipped folder and candidate), written as soon as
it is decided, so the table is the before/after record. Running the script again on a candidate that is
already shipped changes nothing. A shipped agent that leaves its frozen encoder to a folder a rebuild would
replace (``models/agents/*`` exported with ``--encoder-source``) stops the script before anything ships: such an
agent loads only with the encoder it was trained with.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model_card import update_index  # scripts/ is on sys.path when this file runs as a script

from sb3_vpcpm import agent_format
from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME, load_encoder
from sb3_vpcpm.cards import card_text, shipped_name
from sb3_vpcpm.fileio import atomic_write_text, fsync_tree, staging_dir, swap_in
from sb3_vpcpm.pretraining import DatasetError, ProbeResult, dataset_fingerprint, probe_encoder, write_probe_to_artifact

HEADING = "## Rebuilds"
TABLE_HEADER = (
    "| folder | rebuild | before: iterations x batch, wall time | after | probe R^2 before | probe R^2 after | "
    "random encoder | result |\n|---|---|---|---|---|---|---|---|"
)
INTRO = (
    "Encoders rebuilt with more compute (`sweeps/encoders-cpu.yaml`, `sweeps/encoders-cpu-4x.yaml`) against the "
    "ones shipped before, probed on the same dataset (same fingerprint, same held-out episodes; \"re-probed\": the "
    "shipped encoder probed again on the rebuild's data, where this machine's collection of the same seed differs); "
    "`scripts/promote_encoders.py` ships a rebuild only where its mean probe R^2 is higher and writes this table."
)
#: What two probes must share for their R^2 to compare (the precision of the encoder pass may differ: bf16 and
#: fp32 features give R^2 within 1e-4 of each other, and the table says which each used).
COMPARABLE = ("dataset_fingerprint", "test_episodes", "holdout_fraction", "seed", "image_size", "alpha_selection",
              "n_train_frames", "n_test_frames")


@dataclass
class Candidate:
    folder: Path
    config: dict[str, Any]
    probe: dict[str, Any]
    probe_recorded: bool  # whether config.json already holds the probe (else it came from the sweep's probes/)


def candidates(path: Path) -> list[Candidate]:
    """The encoders a sweep root holds (``encoders/*`` with a ``config.json``; their ``.train`` log folders are
    not encoders), or the one artifact ``path`` is (its probe in its config or in ``<path>.probe.json``)."""
    if (path / "encoders").is_dir() and not (path / CONFIG_NAME).is_file():
        folders = sorted(p for p in (path / "encoders").iterdir() if (p / CONFIG_NAME).is_file())
        if not folders:
            raise SystemExit(f"{path}/encoders holds no finished encoder yet: run the sweep to the end first.")
        return [candidate(folder, path / "probes" / f"{folder.name}.json") for folder in folders]
    if not (path / CONFIG_NAME).is_file():
        raise SystemExit(f"{path} is neither an encoder artifact (no {CONFIG_NAME}) nor a sweep root (no encoders/).")
    return [candidate(path, path.with_name(path.name + ".probe.json"))]  # beside it, as paper_scale.py writes it


def candidate(folder: Path, probe_file: Path | None) -> Candidate:
    _, config = load_encoder(folder)  # the weights match their sha256
    recorded = config.get("probe")
    if isinstance(recorded, Mapping) and recorded.get("r2_mean") is not None:
        probe, from_config = dict(recorded), True
    elif probe_file is not None and probe_file.is_file():
        probe, from_config = json.loads(probe_file.read_text()), False
    else:
        raise SystemExit(f"{folder} has no probe result: run `sb3-vpcpm probe --encoder {folder} --data DATA "
                         "--write-card` (or let the sweep finish its probe job) first.")
    if probe.get("encoder_sha256") not in (None, config["weights_sha256"]):
        raise SystemExit(f"{probe_file or folder} is the probe of another encoder (weights sha256 "
                         f"{probe['encoder_sha256'][:16]}, not {config['weights_sha256'][:16]}): probe {folder} again.")
    return Candidate(folder, config, probe, from_config)


def shipped(target: Path) -> Candidate:
    """The shipped encoder ``target`` with its recorded probe, as the first incumbent of its folder."""
    _, config = load_encoder(target)
    probe = config.get("probe")
    if not isinstance(probe, Mapping) or probe.get("r2_mean") is None:
        raise SystemExit(f"{target} has no probe result: run `sb3-vpcpm probe --encoder {target} --data DATA "
                         f"--write-card` and `python scripts/model_card.py {target}` first.")
    return Candidate(target, config, dict(probe), True)


def differences(probe: Mapping[str, Any], other: Mapping[str, Any]) -> list[str]:
    """The :data:`COMPARABLE` keys in which two probes differ."""
    return [key for key in COMPARABLE if probe.get(key) != other.get(key)]


def candidate_data(new: Candidate) -> Path:
    """The dataset the candidate was probed on: its probe's ``dataset_path``, or the data it was trained on, or (in
    a sweep root) ``data/<task>``, whichever holds the fingerprint its probe records."""
    fingerprint = new.probe["dataset_fingerprint"]
    places = [new.probe.get("dataset_path"), (new.config.get("dataset") or {}).get("path"),
              new.folder.parent.parent / "data" / str(new.probe.get("dataset_task"))]
    places = list(dict.fromkeys(Path(p) for p in places if isinstance(p, (str, Path))))
    for place in places:
        try:
            if dataset_fingerprint(place) == fingerprint:
                return place
        except DatasetError:
            continue
    raise SystemExit(f"--reprobe needs the dataset {new.folder} was probed on (fingerprint {fingerprint[:16]}), "
                     f"which is in none of {', '.join(map(str, places))}: collect it again there.")


def reprobe(new: Candidate, incumbent: Candidate) -> dict[str, Any]:
    """Probe the incumbent encoder on the candidate's dataset with the candidate's probe settings (the precision of
    the encoder pass is this machine's, as it may differ between comparable probes)."""
    settings = new.probe
    ridge_alpha = None if settings.get("alpha_selection") == "cv" else settings.get("alpha")
    data = candidate_data(new)
    print(f"probing {incumbent.folder} on {data} (the data of {new.folder}) ...", flush=True)
    probe = probe_encoder(incumbent.folder, data, holdout_fraction=settings["holdout_fraction"],
                          ridge_alpha=ridge_alpha, seed=settings["seed"]).to_dict()
    differ = differences(new.probe, probe)
    if differ:
        why = ("the encoders take other inputs, so they are not rebuilds of one another" if "image_size" in differ
               else "was the candidate probed on part of the frames (--max-frames)? Probe it on all of them")
        raise SystemExit(f"{incumbent.folder} probed on {data} still differs from {new.folder}'s probe in "
                         f"{', '.join(differ)}: {why}.")
    return probe


def comparison(new: Candidate, incumbent: Candidate, allow_reprobe: bool,
               reprobed: dict[str, list[dict[str, Any]]]) -> tuple[dict[str, Any], bool]:
    """The incumbent's probe to compare the candidate with, and whether it was re-probed for it (``reprobed``
    keeps the re-probes by the incumbent's weights, so candidates probed alike share one)."""
    if not new.probe.get("dataset_fingerprint") or not incumbent.probe.get("dataset_fingerprint"):
        raise SystemExit(f"The probe of {new.folder} or of {incumbent.folder} does not record its dataset's "
                         "fingerprint, so they do not compare; probe both again with this version of sb3-vpcpm.")
    differ = differences(new.probe, incumbent.probe)
    if not differ:
        return incumbent.probe, False
    if not allow_reprobe:
        raise SystemExit(
            f"The probes of {new.folder} and {incumbent.folder} differ in {', '.join(differ)}, so their R^2 do not "
            f"compare. Probe the candidate the way the shipped encoder was: `sb3-vpcpm probe --encoder {new.folder} "
            f"--data {incumbent.probe.get('dataset_path', 'DATA')} --write-card` (its dataset: "
            f"{str(incumbent.probe.get('dataset_fingerprint'))[:16]}), then run this again; or pass --reprobe to "
            f"probe {incumbent.folder} on the candidate's data instead.")
    done = reprobed.setdefault(incumbent.config["weights_sha256"], [])
    probe = next((p for p in done if not differences(new.probe, p)), None)
    if probe is None:
        probe = reprobe(new, incumbent)
        done.append(probe)
    return probe, True


def scale(config: Mapping[str, Any], probe: Mapping[str, Any]) -> str:
    wall = (config.get("training") or {}).get("wall_time_s")
    cost = f", {wall / 60:.0f} min" if isinstance(wall, (int, float)) else ""
    return (f"{config['iterations']} x {config['training']['batch_size']}{cost} ({config.get('precision')}; "
            f"probed in {probe.get('precision')})")


def table_row(name: str, incumbent: Candidate, old: Mapping[str, Any], reprobed: bool, after: Candidate,
              result: str) -> str:
    new, mark = after.probe, " (re-probed)" if reprobed else ""
    return (f"| `{name}` | `{after.folder}` | {scale(incumbent.config, old)} | {scale(after.config, new)} | "
            f"{old['r2_mean']:.3f}"
            f"{mark} | {new['r2_mean']:.3f} | {old['random_r2_mean']:.3f} / {new['random_r2_mean']:.3f} | {result} |")


def ship(new: Candidate, target: Path) -> None:
    """Replace ``target`` by the candidate (probe recorded in its config, card rendered for models/)."""
    staging = staging_dir(target)
    try:
        shutil.rmtree(staging)
        shutil.copytree(new.folder, staging)
        if not new.probe_recorded:
            write_probe_to_artifact(staging, ProbeResult.from_dict(new.probe))
        _, config = load_encoder(staging)
        atomic_write_text(staging / MODEL_CARD_NAME, card_text(config, f"models/{target.name}"))
        fsync_tree(staging)
        swap_in(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    update_index(target.parent / "README.md", target, config)


def update_rebuilds(index: Path, key: tuple[str, str], row: str) -> None:
    """Replace or add the row of ``key`` (shipped folder, rebuild) in the "Rebuilds" section of ``index``, adding
    the section before "## Load one" where there is none yet."""
    text = index.read_text()
    if HEADING not in text:
        section = f"{HEADING}\n\n{INTRO}\n\n{TABLE_HEADER}\n\n"
        text = text.replace("## Load one", section + "## Load one", 1) if "## Load one" in text else (
            text.rstrip("\n") + "\n\n" + section)
    lines = text.splitlines()
    start = lines.index(HEADING)
    header = next(i for i in range(start, len(lines)) if lines[i].startswith("|---"))
    end = header + 1
    while end < len(lines) and lines[end].startswith("| `"):
        end += 1
    # keyed by the first two cells whole: a rebuild's cell may have been rewritten by hand into a description
    # with backticks of its own, and two such rows of one folder must stay two rows
    table = {tuple(cell.strip() for cell in line.strip("|").split(" | ")[:2]): line for line in lines[header + 1:end]}
    table[(f"`{key[0]}`", f"`{key[1]}`")] = row
    lines[header + 1:end] = [table[k] for k in sorted(table)]
    atomic_write_text(index, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", type=Path, nargs="+", help="sweep roots or rebuilt encoder artifacts")
    parser.add_argument("--models", type=Path, default=Path("models"), help="the shipped encoders (default: models)")
    parser.add_argument("--dry-run", action="store_true",
                        help="ship nothing and write nothing; print the rows the table would get")
    parser.add_argument("--reprobe", action="store_true",
                        help="where a candidate was probed on other data than the shipped encoder, probe the shipped "
                             "encoder on the candidate's data (minutes per task) instead of stopping")
    args = parser.parse_args(argv)
    found = [c for path in args.paths for c in candidates(path)]
    # Every check, re-probe and decision first, in order: a candidate that wins becomes the one later candidates
    # for its folder are compared with. Then the plan is carried out (or, with --dry-run, printed).
    incumbents: dict[Path, Candidate] = {}
    reprobed: dict[str, list[dict[str, Any]]] = {}
    plan: list[tuple[Candidate, Path, str | None, bool]] = []
    for new in found:
        target = args.models / shipped_name(new.config)
        if target not in incumbents:
            if not (target / CONFIG_NAME).is_file():
                raise SystemExit(f"{new.folder} would be {target}, which is not shipped: scripts/build_models.sh "
                                 "adds a new task; this script replaces shipped encoders by better ones.")
            incumbents[target] = shipped(target)
        incumbent = incumbents[target]
        if new.config["weights_sha256"] == incumbent.config["weights_sha256"]:
            plan.append((new, target, None, False))
            continue
        old_probe, was_reprobed = comparison(new, incumbent, args.reprobe, reprobed)
        better = new.probe["r2_mean"] > old_probe["r2_mean"]
        result = "**shipped**" if better else "kept the shipped one"
        plan.append((new, target, table_row(target.name, incumbent, old_probe, was_reprobed, new, result), better))
        if better:
            incumbents[target] = new
    held = {target: agent_format.referencing_agents(args.models / "agents", target)
            for _, target, _, better in plan if better}
    if any(held.values()):
        message = "; ".join(
            f"{', '.join(str(a) for a in agents)} leave their frozen encoder to {target}, which a rebuild would replace"
            for target, agents in held.items() if agents) + (
            ". Train those agents on the rebuilt encoder first, or export them again without --encoder-source "
            "(the encoder stored in the agent folder).")
        if not args.dry_run:
            raise SystemExit("Nothing shipped: " + message)
        print("Would stop before shipping: " + message)
    for new, target, row, better in plan:
        if row is None:
            print(f"{new.folder}: already shipped as {target}")
            continue
        print(row)
        if args.dry_run:
            continue
        if better:
            ship(new, target)
        update_rebuilds(args.models / "README.md", (target.name, str(new.folder)), row)


if __name__ == "__main__":
    sys.exit(main())
