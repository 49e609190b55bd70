# Table 3 / Figure 8 at CPU scale: the shipped encoders' first recipe (2500 iterations), RAD at batch 128 with 256-wide heads, frozen
# (features cached) and fine-tuned, 20k environment steps, 3 seeds.
#   sb3-vpcpm sweep sweeps/table3-cpu.yaml
name: table3-cpu
root: runs/sweeps/table3-cpu
tasks: [cartpole-swingup, walker-walk, reacher-easy]
objectives: [vpcpm]
transfer:
  cartpole-swingup: [cartpole-swingup_sparse, cartpole-balance, cartpole-balance_sparse]
  walker-walk: [walker-stand]
  reacher-easy: [reacher-hard]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
pretrain: {resources: {num_cpus: 1}, args: {iterations: 2500, batch_size: 128}}
probe: {resources: {num_cpus: 1}}
train:
  resources: {num_cpus: 1}
  grid:
    - {algo: [rad], encoder: [pretrained], mode: [frozen, finetune], seed: [0, 1, 2]}
    - {algo: [rad], encoder: [scratch], mode: [finetune], seed: [0, 1, 2]}
  args:
    env_steps: 20000
    eval_freq: 5000
    eval_episodes: 5
    algo_overrides: {batch_size: 128}
    policy_overrides: {net_arch: [256, 256]}
