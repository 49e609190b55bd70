# Off-the-shelf agents: RAD on the shipped encoders (models/TASK), frozen as RAD/CURL freeze (fixed convs, each
# network's projection trained) with the conv-map cache, at the paper's RL settings (batch 512, hidden 1024,
# Table 1), 100k environment steps, 3 seeds per task, plus a frozen random-conv control (1 seed per task). The
# shipped encoders are fast-profile, so the envs render fast too. One core per job. The heads run under bf16
# autocast where the CPU has native bf16 (`head_precision: auto`: 95 against 269 ms an update at batch 512 on an
# AVX512-BF16 CPU, no harm at 20k steps in docs/results.md's feature-cache study) and in fp32 elsewhere, where bf16
# is emulated and 21x slower (5.5 s against 258 ms on an AVX2-only CPU); run.json records what it resolved to. A run resumes only with the algo_overrides it started with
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
    algo_overrides: {head_precision: auto}
