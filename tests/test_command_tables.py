"""The two tables of commands and their Python functions (docs/pipeline.md, the CLI's docstring) name every command."""

import re
from pathlib import Path

import sb3_vpcpm.cli as cli

ROOT = Path(__file__).resolve().parents[1]


def test_docs_pipeline_table_lists_every_command():
    text = (ROOT / "docs" / "pipeline.md").read_text()
    table = text.split("## Commands and their Python functions", 1)[1].split("\n\n")[2]
    rows = dict(re.findall(r"^\| `([a-z-]+)` \| `(sb3_vpcpm\.[\w.]+)`", table, flags=re.M))
    assert sorted(rows) == sorted(cli.main.commands)
    for command, function in rows.items():  # the function a row names is the one the command's help names
        assert function.rsplit(".", 1)[1] in cli.main.commands[command].help, command


def test_cli_docstring_table_lists_every_command():
    rows = re.findall(r"^([a-z-]+) +:func:`", cli.__doc__, flags=re.M)
    assert sorted(rows) == sorted(cli.main.commands)
