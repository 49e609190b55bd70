"""Render the model card of a shipped encoder (models/DOMAIN-TASK) and its row in models/README.md.

    python scripts/model_card.py models/cheetah-run [models/walker-walk ...]

Run by ``scripts/build_models.sh`` after ``sb3-vpcpm probe --write-card``. The card is
:func:`sb3_vpcpm.cards.card_text` of the folder's ``config.json`` (so a second run changes nothing); the table
row of the folder in ``models/README.md`` (:func:`sb3_vpcpm.cards.index_row`) is replaced or added, and the
"Not shipped yet" line lists the paper's tasks that have no folder.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME
from sb3_vpcpm.cards import card_text, index_row
from sb3_vpcpm.envs import PAPER_TASKS
from sb3_vpcpm.fileio import atomic_write_text

#: The folder of models/ that holds the shipped agents (their table in models/README.md is not this script's).
AGENTS_DIR = "agents"


def encoder_rows(lines: list[str]) -> list[int]:
    """The indices of the encoders' rows in the index (the shipped agents' rows, ``agents/NAME``, are not)."""
    return [i for i, line in enumerate(lines) if line.startswith("| [`") and not line.startswith(f"| [`{AGENTS_DIR}/")]


def update_index(index: Path, folder: Path, config: dict) -> None:
    lines = index.read_text().splitlines()
    row = index_row(folder.name, config)
    rows = encoder_rows(lines)
    mine = [i for i in rows if lines[i].startswith(f"| [`{folder.name}`]")]
    if mine:
        lines[mine[0]] = row
    else:
        first_table = next((i + 1 for i, line in enumerate(lines) if line.startswith("|---")), len(lines))
        lines.insert(rows[-1] + 1 if rows else first_table, row)  # the encoders' table comes first
    shipped = {lines[i].split("`")[1] for i in encoder_rows(lines)}
    missing = [f"{d}-{t}" for d, t in PAPER_TASKS if f"{d}-{t}" not in shipped]  # RAD-style ones (crop)
    note = f"Not shipped yet: {', '.join(missing)}; `scripts/build_models.sh TASK` builds each.\n" if missing else ""
    text = re.sub(r"Not shipped yet:.*?builds each\.\n", note, "\n".join(lines) + "\n", flags=re.S)
    atomic_write_text(index, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", type=Path, nargs="+", help="models/DOMAIN-TASK")
    parser.add_argument("--index", type=Path, default=None, help="models/README.md (default: next to each folder)")
    args = parser.parse_args()
    for folder in args.folders:
        config = json.loads((folder / CONFIG_NAME).read_text())
        if "probe" not in config:
            parser.error(f"{folder} has no probe result: run `sb3-vpcpm probe --encoder {folder} --data DATA "
                         "--write-card` first.")
        atomic_write_text(folder / MODEL_CARD_NAME, card_text(config, f"models/{folder.name}"))
        update_index(args.index or folder.parent / "README.md", folder, config)
        print(f"card and index updated: {folder}")


if __name__ == "__main__":
    main()
