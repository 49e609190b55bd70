# Figure 5 at CPU scale: every objective pretrained with the shipped encoders' first recipe (2500 iterations at batch
# 128), probed, then RAD fine-tuned at batch 128 with 256-wide heads for 20k environment steps, 3 seeds.
#   sb3-vpcpm sweep sweeps/figure5-cpu.yaml --task cartpole-swingup
name: figure5-cpu
root: runs/sweeps/figure5-cpu
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm, vae, curl, pm, atc]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
pretrain: {resources: {num_cpus: 1}, args: {iterations: 2500, batch_size: 128}}
probe: {resources: {num_cpus: 1}}
train:
  resources: {num_cpus: 1}
  grid: {algo: [rad], encoder: [pretrained], mode: [finetune], seed: [0, 1, 2]}
  args:
    env_steps: 20000
    eval_freq: 5000
    eval_episodes: 5
    algo_overrides: {batch_size: 128}
    policy_overrides: {net_arch: [256, 256]}
