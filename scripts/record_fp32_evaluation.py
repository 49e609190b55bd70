"""Add what any CPU reproduces to agent folders exported before it was recorded: ``evaluation_fp32`` (the evaluation
protocol with the encoder in fp32) and ``action_check`` (deterministic fp32 actions on recorded observations), then
render the card again. ``config.json`` is not among the files it hashes, so the folder stays valid.

    python scripts/record_fp32_evaluation.py models/agents/*

An export of sb3_vpcpm 0.3 or later records both itself (``sb3-vpcpm export``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sb3_vpcpm.agent_format import CONFIG_NAME, MODEL_CARD_NAME, config_bytes
from sb3_vpcpm.agents import load_agent
from sb3_vpcpm.cards import agent_card_text
from sb3_vpcpm.fileio import atomic_write_bytes, atomic_write_text
from sb3_vpcpm.training import fp32_records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--card-path", default="models/agents/{name}", help="the path the card names ({name}: folder)")
    args = parser.parse_args()
    for folder in args.folders:
        config = json.loads((folder / CONFIG_NAME).read_text())
        evaluation = config["evaluation"]
        model = load_agent(folder, device="cpu")
        config.update(fp32_records(model, config["pixel_spec"], evaluation["episodes"], evaluation["env_seed"]))
        atomic_write_bytes(folder / CONFIG_NAME, config_bytes(config))
        atomic_write_text(folder / MODEL_CARD_NAME, agent_card_text(config, args.card_path.format(name=folder.name)))
        print(f"{folder.name}: recorded {evaluation['encoder_precision']} {evaluation['mean']:.1f}, "
              f"fp32 {config['evaluation_fp32']['mean']:.1f} ± {config['evaluation_fp32']['std']:.1f}")


if __name__ == "__main__":
    main()
