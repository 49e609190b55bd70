# Rebuild the shipped encoders at twice their compute: the shipped recipe (25k/50k fast-profile transitions at
# 100 px, vpcpm at batch 128) for 5000 iterations instead of 2500, then the probe. No train section: encoders
# only. Copy an encoder into models/ (with scripts/model_card.py) only where its probe beats the shipped one's.
# Four times the compute for one task: --task cartpole-swingup with pretrain.args.iterations 10000.
#   sb3-vpcpm sweep sweeps/encoders-cpu.yaml
name: encoders-cpu
root: runs/sweeps/encoders-cpu
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm]
collect: {resources: {num_cpus: 1}, args: {image_size: 100, render_profile: fast}}
pretrain: {resources: {num_cpus: 1}, args: {iterations: 5000, batch_size: 128}}
probe: {resources: {num_cpus: 1}}
