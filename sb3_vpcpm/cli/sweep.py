"""``sb3-vpcpm sweep``: a grid of collect -> pretrain -> probe -> train jobs on Ray."""

from __future__ import annotations

import click

from sb3_vpcpm.cli._common import user_errors


@click.command("sweep")
@click.argument("spec", type=click.Path(exists=True, dir_okay=False))
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="Where the runs go (local or shared filesystem)  [default: the spec's root]")
@click.option("--address", default=None,
              help="Ray cluster to join: auto, or ray://HOST:10001  [default: a local Ray on this machine's cores]")
@click.option("--max-retries", type=click.IntRange(min=0), default=3, show_default=True,
              help="Retries of a job whose worker or node died (it resumes from its checkpoint).")
@click.option("--no-report", is_flag=True, help="Do not write ROOT/report at the end.")
@click.option("--task", "tasks", multiple=True, help="Only these of the spec's tasks (repeatable).")
@click.option("--seeds", default=None, help="Train these seeds instead of the spec's, e.g. 0,1 (0 to 2**32 - 1).")
@click.option("--max-jobs", type=click.IntRange(min=1), default=None,
              help="Refuse a sweep of more jobs than this, before it is planned  [default: sb3_vpcpm.sweep.MAX_JOBS, "
                   "see docs/sweeps.md]")
@user_errors
def sweep_command(spec: str, root: str | None, address: str | None, max_retries: int, no_report: bool,
                  tasks: tuple[str, ...], seeds: str | None, max_jobs: int | None) -> None:
    """Run the sweep SPEC (YAML or TOML) on Ray; finished runs are skipped (sb3_vpcpm.sweep.run_sweep)."""
    from sb3_vpcpm.sweep import MAX_JOBS, load_spec, narrow, run_sweep  # ray and pyyaml load when they are needed
    try:
        seed_list = [int(seed) for seed in seeds.split(",")] if seeds else None
    except ValueError:
        shown = repr(seeds if len(seeds) <= 100 else seeds[:100] + "...")  # --seeds may be long
        raise click.BadParameter(f"{shown} is not a comma-separated list of integers", param_hint="--seeds") from None
    chosen = narrow(load_spec(spec), list(tasks), seed_list)
    status = run_sweep(chosen, root, address=address, max_retries=max_retries, report=not no_report,
                       max_jobs=MAX_JOBS if max_jobs is None else max_jobs)
    failed = {run_id: state for run_id, state in status.items() if state.startswith("failed")}
    done = sum(state in ("done", "skipped") for state in status.values())
    click.echo(f"{done} of {len(status)} jobs done or already done, {len(failed)} failed")
    if failed:
        raise click.ClickException("failed: " + ", ".join(sorted(failed)))


COMMANDS = (sweep_command,)
