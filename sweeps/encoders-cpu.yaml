# Rebuild the shipped encoders at twice their compute: the shipped recipe (25k/50k fast-profile transitions at
# 100 px, vpcpm at batch 128) for 5000 iterations instead of 2500, then the probe. No train section: encoders
# only. cartpole-swingup and ball_in_cup-catch get four times the compute in encoders-cpu-4x.yaml. The sweep
# collects the shipped encoders' data again with the same seed (on another CPU the frames can differ, and with
# them the fingerprint: ball_in_cup-catch's did, cartpole-swingup's did not); then
#   python scripts/promote_encoders.py runs/sweeps/encoders-cpu --reprobe
# ships each rebuild whose probe beats the shipped encoder's (probed again on the rebuild's data where the two
# datasets differ) and writes the before/after table in models/README.md.
#   sb3-vpcpm sweep sweeps/encoders-cpu.yaml
name: encoders-cpu
root: runs/sweeps/encoders-cpu
tasks: [finger-spin, reacher-easy, cheetah-run, walker-walk]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
# output_activation tanh: the shipped encoders' (pretrained before the choice existed), so that rebuilds probe
# against them on equal terms
pretrain: {resources: {num_cpus: 1}, args: {iterations: 5000, batch_size: 128, output_activation: tanh}}
probe: {resources: {num_cpus: 1}}
