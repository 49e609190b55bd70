"""The two tables of commands and their Python functions (docs/pipeline.md, the CLI's docstring) name every command,
each with the function its ``--help`` names."""

import re
from pathlib import Path

import sb3_vpcpm.cli as cli

ROOT = Path(__file__).resolve().parents[1]


def _help_function(command: str) -> str:
    """The first dotted sb3_vpcpm name a command's help gives, e.g. ``sb3_vpcpm.training.train_agent``."""
    return re.search(r"sb3_vpcpm(?:\.\w+)+", cli.main.commands[command].help).group()


def test_docs_pipeline_table_lists_every_command():
    text = (ROOT / "docs" / "pipeline.md").read_text()
    section = text.split("## Commands and their Python functions", 1)[1].split("\n## ", 1)[0]
    rows = dict(re.findall(r"^\| `([a-z-]+)` \| `(sb3_vpcpm(?:\.\w+)+)`", section, flags=re.M))
    assert sorted(rows) == sorted(cli.main.commands)
    assert rows == {command: _help_function(command) for command in rows}


def test_cli_docstring_table_lists_every_command():
    rows = dict(re.findall(r"^([a-z-]+) +:func:`(sb3_vpcpm(?:\.\w+)+)`", cli.__doc__, flags=re.M))
    assert sorted(rows) == sorted(cli.main.commands)
    assert rows == {command: _help_function(command) for command in rows}
