# Rebuild two shipped encoders at four times their first compute: the shipped recipe (25k fast-profile transitions
# at 100 px, vpcpm at batch 128) for 10000 iterations instead of 2500 (cartpole-swingup's rebuild shipped at
# 10000 iterations), then the probe; the other four tasks are in
# encoders-cpu.yaml (twice). A run checkpoints every 500 iterations (about 20 min here) and resumes when the sweep
# starts again; iterations are not part of a run's identity, so a run of the same recipe left in this root's
# encoders/<task>-vpcpm.train (a shorter one, or a copy of one) continues into this one.
#   sb3-vpcpm sweep sweeps/encoders-cpu-4x.yaml
#   python scripts/promote_encoders.py runs/sweeps/encoders-cpu-4x --reprobe   (see encoders-cpu.yaml)
name: encoders-cpu-4x
root: runs/sweeps/encoders-cpu-4x
tasks: [cartpole-swingup, ball_in_cup-catch]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
# output_activation tanh: the shipped encoders' (and the copied checkpoints', pretrained before the choice existed)
pretrain: {resources: {num_cpus: 1}, args: {iterations: 10000, batch_size: 128, checkpoint_every: 500,
                                            output_activation: tanh}}
probe: {resources: {num_cpus: 1}}
