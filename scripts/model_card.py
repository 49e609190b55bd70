"""Finish the model card of a shipped encoder (models/DOMAIN-TASK) and its row in models/README.md.

    python scripts/model_card.py models/cheetah-run [--scale cpu|paper]

Run by ``scripts/build_models.sh`` after ``sb3-vpcpm probe --write-card``. Everything comes from the folder's
``config.json`` (task, pixel spec, data, iterations, batch, device, precision, wall time, probe R^2), so running
it again gives the same files. The card gets a "Use it" and a "How it was built" section between
``sb3-vpcpm:build`` markers, placed before the probe section; the table row of the folder is replaced or added.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from sb3_vpcpm.fileio import atomic_write_text

START = "<!-- sb3-vpcpm:build:start (written by scripts/model_card.py) -->"
END = "<!-- sb3-vpcpm:build:end -->"
PROBE_START = "<!-- sb3-vpcpm:probe:start"
PLANET_TASKS = ("cartpole-swingup", "ball_in_cup-catch", "finger-spin", "cheetah-run", "walker-walk", "reacher-easy")


def _thousands(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 else f"{n:,}"


def build_section(folder: Path, config: dict, scale: str) -> str:
    name = folder.name
    spec = config["pixel_spec"]
    training = config["training"]
    transitions = config["dataset"]["transitions"]
    minutes = training["wall_time_s"] / 60
    where = "on a GPU" if config["device"].startswith("cuda") else "on a 2-core CPU shared with other jobs"
    size = spec["image_size"]
    crop = config["image_size"]
    profile = spec["render_profile"]
    env = f'make_dmc_env("{spec["domain"]}", "{spec["task"]}", image_size={size}, render_profile="{profile}")'
    scale_line = ("CPU scale, not the paper's scale" if scale == "cpu" else "the paper's scale")
    scale_env = "" if scale == "cpu" else "SCALE=paper DEVICE=cuda "
    collect = (f"sb3-vpcpm collect --task {name} --image-size {size} --render-profile {profile} --seed 0 "
               f"--out data/{name}")
    batch = training["batch_size"]
    pretrain = (f"sb3-vpcpm pretrain --data data/{name} --objective {config['objective']['name']} --out ... "
                f"--iterations {config['iterations']} --batch-size {batch}")
    paper_iters = _thousands(transitions)
    return f"""{START}
## Use it

```python
from stable_baselines3 import SAC
from sb3_vpcpm import make_dmc_env, vpcpm_policy_kwargs
model = SAC("RADSACPolicy", {env},
            policy_kwargs=vpcpm_policy_kwargs("models/{name}", freeze=True))
```

or `sb3-vpcpm train --task {name} --encoder models/{name} --mode frozen`.

It expects {config['frame_stack'] * 3}x{crop}x{crop} inputs (stacks of {config['frame_stack']} RGB frames); \
{size}x{size} renders are center-cropped when acting. It was trained on the **{profile}** render profile: envs \
with another profile get a warning.

## How it was built ({scale_line})

```bash
{scale_env}scripts/build_models.sh {name}
# = {collect}
#   {pretrain}
#   sb3-vpcpm probe --encoder ... --data data/{name} --write-card
```

{_thousands(transitions)} random-policy transitions (the paper's count), {config['iterations']} iterations at \
batch {batch} ({minutes:.0f} min {where}, {config['precision']}). The paper's scale ({paper_iters} iterations at \
batch 512): `SCALE=paper DEVICE=cuda scripts/build_models.sh {name}`. License: MIT.
{END}
"""


def update_card(folder: Path, config: dict, scale: str) -> None:
    card_path = folder / "README.md"
    card = card_path.read_text()
    section = build_section(folder, config, scale)
    if START in card and END in card:
        card = card[: card.index(START)] + section.rstrip("\n") + card[card.index(END) + len(END) :]
    else:
        # Cards finished by hand before this script existed: their "## Use it" block is replaced.
        card = re.sub(r"## Use it\n.*?(?=" + re.escape(PROBE_START) + r"|\Z)", "", card, flags=re.S)
        at = card.find(PROBE_START)
        card = card + "\n" + section if at < 0 else card[:at] + section + "\n" + card[at:]
    atomic_write_text(card_path, card)


def table_row(folder: Path, config: dict) -> str:
    spec, training, probe = config["pixel_spec"], config["training"], config["probe"]
    device = "GPU" if config["device"].startswith("cuda") else "CPU (2 cores)"
    data = (f"{_thousands(config['dataset']['transitions'])} random transitions, {spec['image_size']}x"
            f"{spec['image_size']}, {spec['render_profile']} profile")
    return (f"| [`{folder.name}`]({folder.name}/README.md) | {config['objective']['name']} | {data} | "
            f"{config['iterations']} x {training['batch_size']} | {device}, {config['precision']}, "
            f"{training['wall_time_s'] / 60:.0f} min | **{probe['r2_mean']:.3f}** / {probe['random_r2_mean']:.3f} |")


def update_index(index: Path, folder: Path, config: dict) -> None:
    text = index.read_text()
    lines = text.splitlines()
    row = table_row(folder, config)
    key = f"| [`{folder.name}`]"
    rows = [i for i, line in enumerate(lines) if line.startswith("| [`")]
    mine = [i for i in rows if lines[i].startswith(key)]
    if mine:
        lines[mine[0]] = row
    else:
        lines.insert(rows[-1] + 1 if rows else len(lines), row)
    shipped = {line.split("`")[1] for line in lines if line.startswith("| [`")}
    missing = [task for task in PLANET_TASKS if task not in shipped]
    text = "\n".join(lines) + "\n"
    note = (f"Not shipped yet: {', '.join(missing)}; `scripts/build_models.sh TASK` builds each.\n" if missing
            else "")
    text = re.sub(r"Not shipped yet:.*?builds each\.\n", note, text, flags=re.S)
    atomic_write_text(index, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="models/DOMAIN-TASK")
    parser.add_argument("--scale", choices=("cpu", "paper"), default="cpu")
    parser.add_argument("--index", type=Path, default=None, help="models/README.md (default: next to FOLDER)")
    args = parser.parse_args()
    config = json.loads((args.folder / "config.json").read_text())
    if "probe" not in config:
        parser.error(f"{args.folder} has no probe result: run `sb3-vpcpm probe --encoder {args.folder} --data DATA "
                     "--write-card` first.")
    update_card(args.folder, config, args.scale)
    update_index(args.index or args.folder.parent / "README.md", args.folder, config)
    print(f"card and index updated: {args.folder}")


if __name__ == "__main__":
    main()
