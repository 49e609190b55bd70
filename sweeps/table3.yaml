# Table 3 / Figure 8: encoders pretrained on a source task, reused on unseen tasks of the same domain, frozen and
# fine-tuned, against RAD from scratch; 5 seeds, 100k environment steps, the paper's scale.
#   sb3-vpcpm sweep sweeps/table3.yaml --address auto
name: table3
root: runs/sweeps/table3
tasks: [cartpole-swingup, walker-walk, reacher-easy]
objectives: [vpcpm]
transfer:
  cartpole-swingup: [cartpole-swingup_sparse, cartpole-balance, cartpole-balance_sparse]
  walker-walk: [walker-stand]
  reacher-easy: [reacher-hard]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: paper}}
pretrain: {resources: {num_cpus: 4, num_gpus: 1}}
probe: {resources: {num_cpus: 2, num_gpus: 0.25}}
train:
  resources: {num_cpus: 2, num_gpus: 0.25}
  grid:
    - {algo: [rad], encoder: [pretrained], mode: [frozen, finetune], seed: [0, 1, 2, 3, 4]}
    - {algo: [rad], encoder: [scratch], mode: [finetune], seed: [0, 1, 2, 3, 4]}
  args: {env_steps: 100000, eval_freq: 10000, eval_episodes: 10}
