# Figure 5: RAD (fine-tuned) initialised by VPCPM against the other pretraining objectives (the VAE row's
# reconstruction, CURL, PM, ATC; PC3 is not implemented), six tasks, 5 seeds, 100k environment steps.
#   sb3-vpcpm sweep sweeps/figure5.yaml --address auto
name: figure5
root: runs/sweeps/figure5
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm, vae, curl, pm, atc]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: paper}}
pretrain: {resources: {num_cpus: 4, num_gpus: 1}}
probe: {resources: {num_cpus: 2, num_gpus: 0.25}}
train:
  resources: {num_cpus: 2, num_gpus: 0.25}
  grid: {algo: [rad], encoder: [pretrained], mode: [finetune], seed: [0, 1, 2, 3, 4]}
  args: {env_steps: 100000, eval_freq: 10000, eval_episodes: 10}
