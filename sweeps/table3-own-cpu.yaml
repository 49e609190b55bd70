# Table 3's in-domain reference at CPU scale: an encoder pretrained on cartpole-balance's own random-policy data at
# the shipped encoders' recipe (25k fast-profile transitions at 100 px, vpcpm at batch 128, 10000 iterations, as
# models/cartpole-swingup was), probed, then the same RAD arm as sweeps/table3-cpu.yaml on it (frozen, conv-map
# cache, the paper's RL settings, 100k environment steps, 3 seeds), so that the transfer table reads
# source encoder / own encoder / random control side by side (`sb3-vpcpm report` over both roots).
#   sb3-vpcpm sweep sweeps/table3-own-cpu.yaml
name: table3-own-cpu
root: runs/sweeps/table3-own-cpu
tasks: [cartpole-balance]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
# output_activation tanh: the recipe of the shipped source encoders (pretrained before the choice existed), so that
# own and source encoders differ in their data only
pretrain: {resources: {num_cpus: 1}, args: {iterations: 10000, batch_size: 128, checkpoint_every: 500,
                                            output_activation: tanh}}
probe: {resources: {num_cpus: 1}}
train:
  resources: {num_cpus: 1}
  grid:
    - {algo: [rad], encoder: [pretrained], mode: [frozen], seed: [0, 1, 2]}
  args:
    env_steps: 100000
    eval_freq: 10000
    eval_episodes: 10
    render_profile: fast
    algo_overrides: {head_precision: auto}
