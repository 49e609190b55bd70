# Table 2 of the paper at its scale: RAD and DrQ from scratch and initialised by VPCPM (fine-tuned), six tasks,
# 5 seeds, 100k environment steps (120 runs). Pretraining at the paper's scale (25k/50k transitions, as many
# iterations, batch 512; dm_control's default rendering) wants a GPU; see docs/sweeps.md.
#   sb3-vpcpm sweep sweeps/table2.yaml --address auto
name: table2
root: runs/sweeps/table2
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: paper}}
pretrain: {resources: {num_cpus: 4, num_gpus: 1}}
probe: {resources: {num_cpus: 2, num_gpus: 0.25}}
train:
  resources: {num_cpus: 2, num_gpus: 0.25}
  grid: {algo: [rad, drq], encoder: [scratch, pretrained], mode: [finetune], seed: [0, 1, 2, 3, 4]}
  args: {env_steps: 100000, eval_freq: 10000, eval_episodes: 10}
