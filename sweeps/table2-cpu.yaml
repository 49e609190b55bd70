# Table 2 at CPU scale: the shipped encoders' first recipe (25k/50k fast-profile transitions, 2500 iterations at batch
# 128), RAD and DrQ fine-tuned at batch 128 with 256-wide heads for 20k environment steps, 3 seeds. One core per
# job. For one task and 2 seeds (what docs/results.md reports):
#   sb3-vpcpm sweep sweeps/table2-cpu.yaml --task cartpole-swingup --seeds 0,1
name: table2-cpu
root: runs/sweeps/table2-cpu
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
pretrain: {resources: {num_cpus: 1}, args: {iterations: 2500, batch_size: 128}}
probe: {resources: {num_cpus: 1}}
train:
  resources: {num_cpus: 1}
  grid: {algo: [rad, drq], encoder: [scratch, pretrained], mode: [finetune], seed: [0, 1, 2]}
  args:
    env_steps: 20000
    eval_freq: 5000
    eval_episodes: 5
    algo_overrides: {batch_size: 128}
    policy_overrides: {net_arch: [256, 256]}
