# The A/B of the reference frozen mode (issue: "Frozen and fine-tuned exactly as RAD/CURL do it"): the new arm on the
# two tasks furthest from the paper, cartpole-swingup and walker-walk, 3 seeds each, at sweeps/agents.yaml's settings
# and in its root, so that these runs count for the six-task retrain (`sb3-vpcpm sweep sweeps/agents.yaml` skips
# them as done). The old arm is sb3_vpcpm 0.2's recorded runs (results/runs/agents-bf16). No random-conv control
# here: sweeps/agents.yaml has one per task.
#   sb3-vpcpm sweep sweeps/frozen-ab.yaml
name: frozen-ab
root: runs/sweeps/agents
tasks: [cartpole-swingup, walker-walk]
objectives: [vpcpm]
encoders: models/{task}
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
