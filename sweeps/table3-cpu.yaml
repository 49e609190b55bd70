# Table 3 / Figure 8 at CPU scale: does a shipped encoder serve the tasks of its domain it was not pretrained for?
# RAD on the shipped source encoders (models/{task}), frozen as RAD/CURL freeze (fixed convs, projections trained)
# with the conv-map cache, at the paper's RL settings (batch 512, 1024-wide heads, Table 1), 100k environment steps,
# evaluated every 10k over 10 episodes: 3 seeds on every target (the issue asks at least 2 on walker-stand and
# reacher-hard; the plan runs the cartpole targets first, so a run short of time can stop after their seeds), and a
# frozen random-conv control per target (1 seed). The in-domain reference (an encoder pretrained on the target's own
# random data at the shipped recipe) is sweeps/table3-own-cpu.yaml. Fine-tuned arms are in the paper-scale spec
# (table3.yaml): a RAD fine-tune update at batch 512 takes seconds on a CPU core.
#   sb3-vpcpm sweep sweeps/table3-cpu.yaml
#   sb3-vpcpm sweep sweeps/table3-cpu.yaml --task cartpole-swingup    # the three cartpole targets alone
name: table3-cpu
root: runs/sweeps/table3-cpu
tasks: [cartpole-swingup, walker-walk, reacher-easy]
objectives: [vpcpm]
encoders: models/{task}
transfer:
  cartpole-swingup: [cartpole-swingup_sparse, cartpole-balance, cartpole-balance_sparse]
  walker-walk: [walker-stand]
  reacher-easy: [reacher-hard]
train:
  resources: {num_cpus: 1}
  grid:
    - {algo: [rad], encoder: [pretrained], mode: [frozen], seed: [0, 1, 2]}
    - {algo: [rad], encoder: [scratch], mode: [frozen], seed: [0]}
  args:
    env_steps: 100000
    eval_freq: 10000
    eval_episodes: 10
    render_profile: fast
    algo_overrides: {head_precision: auto}
