"""Ship rebuilt encoders that beat the shipped ones on the probe, and keep the before/after table in models/README.md.

    python scripts/promote_encoders.py runs/sweeps/encoders-cpu/encoders/* [--models models] [--dry-run]

Each argument is an encoder artifact with a probe in its ``config.json`` (what ``sb3-vpcpm sweep`` writes under
``ROOT/encoders``, or ``sb3-vpcpm probe --write-card``). Its shipped counterpart is ``models/<domain>-<task>``
(``-drq`` for shift-augmented ones, :func:`sb3_vpcpm.cards.shipped_name`). The two probes must come from the same
dataset (the same fingerprint: the sweep collects the shipped recipe's data again, bit for bit); otherwise the
script stops and says which command probes the shipped encoder on the candidate's data. A candidate whose mean
probe R^2 is higher replaces the shipped folder (copied into a staging folder next to it, then swapped in, so an
interruption leaves the old one whole), gets its card rendered for ``models/`` and its row in the index
(``scripts/model_card.py``). Either way its row in the "Rebuilds" table of ``models/README.md`` records both
encoders, so the table is the before/after record; running the script again on a candidate already shipped
changes nothing.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from model_card import update_index  # scripts/ is on sys.path when this file runs as a script

from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME
from sb3_vpcpm.cards import card_text, shipped_name
from sb3_vpcpm.fileio import atomic_write_text, swap_in

HEADING = "## Rebuilds"
TABLE_HEADER = (
    "| folder | before: iterations x batch, wall time | probe R^2 before | after: iterations x batch, wall time | "
    "probe R^2 after | random encoder | result |\n|---|---|---|---|---|---|---|"
)
INTRO = (
    "Encoders rebuilt with more compute (`sweeps/encoders-cpu.yaml`, `sweeps/encoders-cpu-4x.yaml`) against the "
    "ones shipped before, probed on the same dataset (same fingerprint); `scripts/promote_encoders.py` ships a "
    "rebuild only where its mean probe R^2 is higher and writes this table."
)


def probe_of(config: Mapping[str, Any], folder: Path) -> Mapping[str, Any]:
    probe = config.get("probe")
    if not isinstance(probe, Mapping) or not isinstance(probe.get("r2_mean"), (int, float)):
        raise SystemExit(f"{folder} has no probe result: run `sb3-vpcpm probe --encoder {folder} --data DATA "
                         "--write-card` first.")
    return probe


def scale(config: Mapping[str, Any]) -> str:
    wall = (config.get("training") or {}).get("wall_time_s")
    cost = f", {wall / 60:.0f} min" if isinstance(wall, (int, float)) else ""
    return f"{config['iterations']} x {config['training']['batch_size']}{cost} ({config.get('precision')})"


def table_row(name: str, before: Mapping[str, Any], after: Mapping[str, Any], result: str) -> str:
    old, new = before["probe"], after["probe"]
    return (f"| `{name}` | {scale(before)} | {old['r2_mean']:.3f} | {scale(after)} | {new['r2_mean']:.3f} | "
            f"{new['random_r2_mean']:.3f} | {result} |")


def promote(candidate: Path, models: Path, *, dry_run: bool = False) -> tuple[str, str | None]:
    """Compare ``candidate`` with its shipped counterpart; ship it if its probe is better.

    :return: the folder name in ``models`` and the row for the "Rebuilds" table (None where the candidate is
        already the shipped encoder, so the row written when it was shipped stays)
    """
    new = json.loads((candidate / CONFIG_NAME).read_text())
    new_probe = probe_of(new, candidate)
    name = shipped_name(new)
    target = models / name
    if not (target / CONFIG_NAME).is_file():
        raise SystemExit(f"{candidate} would be {target}, which is not shipped: scripts/build_models.sh adds a new "
                         "task; this script replaces shipped encoders by better ones.")
    old = json.loads((target / CONFIG_NAME).read_text())
    old_probe = probe_of(old, target)
    if new.get("weights_sha256") == old.get("weights_sha256"):
        return name, None
    if new_probe.get("dataset_fingerprint") != old_probe.get("dataset_fingerprint"):
        raise SystemExit(
            f"{candidate} and {target} were probed on different datasets ({new_probe.get('dataset_fingerprint')} "
            f"and {old_probe.get('dataset_fingerprint')}), so their R^2 do not compare. Probe both on one dataset: "
            f"`sb3-vpcpm probe --encoder {target} --data {new_probe.get('dataset_path', 'DATA')} --write-card` "
            "(or the candidate on the shipped encoder's data), then run this again.")
    better = new_probe["r2_mean"] > old_probe["r2_mean"]
    result = ("**shipped**" if better else "kept the shipped one") + (" (dry run)" if dry_run else "")
    if better and not dry_run:
        staging = models / f".{name}.promote-{uuid.uuid4().hex[:8]}"
        shutil.copytree(candidate, staging)
        atomic_write_text(staging / MODEL_CARD_NAME, card_text(new, f"models/{name}"))
        swap_in(staging, target)
        update_index(models / "README.md", target, new)
    return name, table_row(name, old, new, result)


def update_rebuilds(index: Path, rows: dict[str, str]) -> None:
    """Replace or add the rows of ``rows`` (by folder) in the "Rebuilds" section of ``index``, adding the
    section before "## Load one" where there is none yet."""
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
    table = {re.match(r"\| `([^`]+)`", line).group(1): line for line in lines[header + 1:end]}
    table.update(rows)
    lines[header + 1:end] = [table[key] for key in sorted(table)]
    atomic_write_text(index, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("candidates", type=Path, nargs="+", help="rebuilt encoder artifacts (with a probe)")
    parser.add_argument("--models", type=Path, default=Path("models"), help="the shipped encoders (default: models)")
    parser.add_argument("--dry-run", action="store_true", help="write the table only; ship nothing")
    args = parser.parse_args(argv)
    rows = {}
    for candidate in args.candidates:
        name, row = promote(candidate, args.models, dry_run=args.dry_run)
        if row is None:
            print(f"{candidate}: already shipped as {args.models / name}")
            continue
        rows[name] = row
        print(row)
    if rows:
        update_rebuilds(args.models / "README.md", rows)


if __name__ == "__main__":
    sys.exit(main())
