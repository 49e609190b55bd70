# Off-the-shelf agents: RAD on the shipped encoders (models/TASK), frozen with the feature cache, at the paper's RL
# settings (batch 512, hidden 1024, Table 1), 100k environment steps, 3 seeds per task, plus a frozen random
# encoder control (1 seed per task). The shipped encoders are fast-profile, so the envs render fast too. One core
# per job. The heads run under bf16 autocast (`head_precision: bf16`; no harm at 20k steps, batch 128 and
# 256-wide heads, in docs/results.md's feature-cache study): 95 against 269 ms an update at batch 512 on a CPU with
# native bf16 (AVX512-BF16), where a cached update is nearly all heads; on a CPU without native bf16 it is emulated
# and slower, so use `head_precision: fp32` there. A run resumes only with the algo_overrides it started with
# (run.json's algo_extras): one started under another spec is refused as another run, so give such a sweep its
# own --root. `sb3-vpcpm export` then turns the best seed per task into models/agents/. For one task:
#   sb3-vpcpm sweep sweeps/agents.yaml --task cartpole-swingup
name: agents
root: runs/sweeps/agents
tasks: [finger-spin, cartpole-swingup, reacher-easy, cheetah-run, walker-walk, ball_in_cup-catch]
objectives: [vpcpm]
encoders: models/{task}
train:
  resources: {num_cpus: 1}
  grid:
    - {algo: [rad], encoder: [pretrained], mode: [frozen], seed: [0, 1, 2]}
    - {algo: [rad], encoder: [scratch], mode: [frozen], seed: [0]}
  args:
    env_steps: 100000
    eval_freq: 10000
    eval_episodes: 10
    render_profile: fast
    algo_overrides: {head_precision: bf16}
