"""The ``sb3-vpcpm`` command line: a thin layer over Python functions.

Each command parses its options and calls one function of the package (named in its help); importing this
package loads click only, and a command loads what it needs when it runs.

============  ========================================================================
command       Python equivalent
============  ========================================================================
check-env     :func:`sb3_vpcpm.envs.check_env`
collect       :func:`sb3_vpcpm.pretraining.collect_dataset`
pretrain      :func:`sb3_vpcpm.pretraining.pretrain_encoder`
probe         :func:`sb3_vpcpm.pretraining.probe_encoder` (+ ``write_probe_to_artifact``)
push          :func:`sb3_vpcpm.hub.push_encoder` / :func:`sb3_vpcpm.hub.push_agent`
download      :func:`sb3_vpcpm.hub.download` (an encoder or an agent)
train         :func:`sb3_vpcpm.training.train_agent`
evaluate      :func:`sb3_vpcpm.training.evaluate_run` (a run, an agent folder or a hub agent)
export        :func:`sb3_vpcpm.training.export_run` (a finished run -> a shared agent folder)
report        :func:`sb3_vpcpm.report.build_report`
zoo           :func:`sb3_vpcpm.zoo.zoo_train` (rl-zoo3 with RAD and DrQ)
sweep         :func:`sb3_vpcpm.sweep.run_sweep` (Ray; the ``sweep`` extra)
============  ========================================================================
"""

from __future__ import annotations

import click

from sb3_vpcpm.cli import agents, envs, hub, pretraining, sweep
from sb3_vpcpm.cli._common import DEBUG_ENV
from sb3_vpcpm.version import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sb3-vpcpm")
@click.option("--debug", is_flag=True, envvar=DEBUG_ENV,
              help=f"Show the traceback of an error instead of its one-line message (or set {DEBUG_ENV}=1).")
def main(debug: bool) -> None:
    """VPCPM pretrained pixel encoders for Stable-Baselines3.

    Stage 1 pretrains a conv encoder offline on reward-free random-policy data (collect, pretrain,
    probe); stage 2 trains RAD/DrQ agents on top of it, frozen or fine-tuned (train, evaluate, report).
    """


for _module in (envs, pretraining, hub, agents, sweep):
    for _command in _module.COMMANDS:
        main.add_command(_command)

if __name__ == "__main__":
    main()
