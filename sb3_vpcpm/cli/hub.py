"""Hub commands: ``push`` and ``download``."""

from __future__ import annotations

import click

from sb3_vpcpm.cli._common import user_errors


@click.command("push")
@click.argument("path", type=click.Path(exists=True))
@click.option("--repo", "repo_id", required=True, help="Hub repo ORG/NAME (created if missing).")
@click.option("--revision", default=None, help="Branch to commit to (created if missing).  [default: main]")
@click.option("--private", is_flag=True, help="Create the repo private.")
@click.option("--message", "commit_message", default=None, help="Commit message.")
@click.option("--encoder-source", default=None, metavar="hub:ORG/NAME@COMMIT",
              help="An agent that references its encoder by a local folder (models/agents/ do): that encoder, pushed "
                   "before, which the pushed config.json names instead (its sha256 is checked).")
@user_errors
def push_command(path: str, repo_id: str, revision: str | None, private: bool, commit_message: str | None,
                 encoder_source: str | None) -> None:
    """Upload the encoder artifact or shared agent folder (`sb3-vpcpm export`) at PATH to the Hugging Face hub,
    with a model card rendered from its config.json (sb3_vpcpm.hub.push_encoder / push_agent)."""
    from pathlib import Path

    from sb3_vpcpm.artifacts import HUB_PREFIX
    from sb3_vpcpm.hub import artifact_kind, endpoint, push_agent, push_encoder

    folder = Path(path).expanduser()
    folder = folder if folder.is_dir() else folder.parent  # an artifact's file names its folder
    try:
        agent = artifact_kind(folder) == "agent"
    except FileNotFoundError as exc:
        raise click.BadParameter(f"{path} is not an encoder artifact or an agent folder (or one of their files): "
                                 f"{exc}", param_hint="PATH") from None
    if agent:
        sha = push_agent(folder, repo_id, revision=revision, private=private, commit_message=commit_message,
                         encoder_source=encoder_source)
    elif encoder_source is not None:
        raise click.BadParameter(f"{path} is an encoder artifact: --encoder-source is for agent folders.",
                                 param_hint="--encoder-source")
    else:
        sha = push_encoder(folder, repo_id, revision=revision, private=private, commit_message=commit_message)
    click.echo(f"Pushed {path} to {endpoint()}/{repo_id} (commit {sha}).")
    call = "load_agent" if agent else "vpcpm_policy_kwargs"
    click.echo(f"Use it pinned: {call}(\"{HUB_PREFIX}{repo_id}@{sha}\")")


@click.command("download")
@click.argument("spec")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder to copy the artifact into.")
@click.option("--overwrite", is_flag=True, help="Replace an existing artifact folder at --out.")
@user_errors
def download_command(spec: str, out: str, overwrite: bool) -> None:
    """Download the encoder artifact or agent SPEC (hub:ORG/NAME@REVISION) into the cache and copy it to --out
    (sb3_vpcpm.hub.download)."""
    from sb3_vpcpm.artifacts import HUB_PREFIX
    from sb3_vpcpm.hub import artifact_kind, download, is_pinned, parse_hub_spec, resolve

    repo_id, revision = parse_hub_spec(spec)
    commit = resolve(spec, kind=None).name  # one resolution: the cache snapshot is named by its commit
    folder = download(f"{HUB_PREFIX}{repo_id}@{commit}", out, overwrite=overwrite)  # pinned, from the cache
    click.echo(f"Downloaded the {artifact_kind(folder)} {spec} (commit {commit}) to {folder}.")
    if not is_pinned(revision):
        click.echo(f"Pin it for reproducible runs: {HUB_PREFIX}{repo_id}@{commit}")


COMMANDS = (push_command, download_command)
