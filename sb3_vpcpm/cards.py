"""Model cards of encoder artifacts and shared agents: the one place a ``README.md`` card is written.

A card is a rendering of the artifact's ``config.json`` and nothing else, so it can always be rebuilt:
``sb3-vpcpm pretrain`` writes it with the artifact, ``sb3-vpcpm probe --write-card`` rebuilds it after
recording the probe in the config, ``sb3-vpcpm push`` renders it again for the hub (with the hub spec in
its usage lines), and ``scripts/model_card.py`` for the shipped encoders. The sections, in order, are
:data:`SECTIONS`; a section whose data the config lacks is left out. An agent's card (:func:`agent_card_text`,
written by ``sb3-vpcpm export`` and ``push``) has the sections of :data:`AGENT_SECTIONS`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from typing import Any

from huggingface_hub import EvalResult, ModelCard, ModelCardData

from sb3_vpcpm import agent_format
from sb3_vpcpm.artifacts import CONFIG_NAME, HUB_PREFIX, WEIGHTS_NAME
from sb3_vpcpm.envs import default_action_repeat, default_camera_id
from sb3_vpcpm.published import references_for
from sb3_vpcpm.settings import Augmentation, parse_augmentation

LIBRARY_NAME = "sb3-vpcpm"
BASE_TAGS = ("reinforcement-learning", "stable-baselines3", "dm-control", "vpcpm", "pixel-encoder")
#: The paper's pretraining scale: batch 512, as many iterations as transitions.
PAPER_BATCH_SIZE = 512


def card_text(config: Mapping[str, Any], source: str) -> str:
    """The ``README.md`` of an artifact: hub metadata (YAML front matter), then :data:`SECTIONS` in order.

    :param config: the artifact's ``config.json``
    :param source: what its usage lines load, e.g. ``"models/cartpole-swingup"`` or ``"hub:ORG/NAME@main"``
    :return: the card
    """
    body = "\n\n".join(text.strip() for _, render in SECTIONS if (text := render(config, source)))
    data = ModelCardData(library_name=LIBRARY_NAME, license="mit", pipeline_tag="reinforcement-learning",
                         tags=[*BASE_TAGS, *_task_tags(config)])
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}\n"))


# ---------------------------------------------------------------------------------------------- sections
def _summary(config: Mapping[str, Any], source: str) -> str:
    task = task_name(config) or "DeepMind Control pixels"
    return (
        f"# VPCPM pixel encoder: {task} ({objective_name(config)})\n\n"
        "A pretrained convolutional pixel encoder for Stable-Baselines3 agents on DeepMind Control, made with "
        f"[sb3-vpcpm](https://pypi.org/project/sb3-vpcpm/) (VPCPM: visual pretraining via a contrastive "
        "predictive model, Luu et al., Sensors 2022), pretrained offline on reward-free random-policy data.\n\n"
        "| | |\n|---|---|\n" + "\n".join(f"| {label} | {value} |" for label, value in _facts(config))
    )


def _use(config: Mapping[str, Any], source: str) -> str:
    spec = pixel_spec(config)
    size = f"{config['image_size']}x{config['image_size']}"
    renders = f"{spec['image_size']}x{spec['image_size']} renders are center-cropped when acting. " if (
        spec.get("image_size", config["image_size"]) != config["image_size"]) else ""
    algo = "drq" if pretraining_augmentation(config) is Augmentation.SHIFT else "rad"
    buffer_augmentation = ('augmentation="shift", pad=4' if algo == "drq" else
                           f'augmentation="crop", image_size={config["image_size"]}')
    train = (f"`sb3-vpcpm train --task {task_name(config)} --algo {algo} --encoder {source} --mode frozen` trains "
             f"{algo.upper() if algo == 'rad' else 'DrQ'} on it.\n\n" if task_name(config) else "")
    return (
        "## Use it\n\n"
        "```python\n"
        "from stable_baselines3 import SAC\n"
        "from sb3_vpcpm import FeatureCacheReplayBuffer, make_dmc_env, vpcpm_policy_kwargs\n\n"
        f'encoder = "{source}"\n'
        f"env = {env_call(config)}\n"
        'model = SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs(encoder, freeze=True),\n'
        "            replay_buffer_class=FeatureCacheReplayBuffer,  # caches the frozen encoder's features\n"
        f"            replay_buffer_kwargs=dict(encoder=encoder, {buffer_augmentation}),\n"
        "            buffer_size=100_000, learning_starts=100)\n"
        "model.learn(300, progress_bar=True)\n"
        "```\n\n"
        f"{train}"
        f"It takes {config['frame_stack'] * 3}x{size} inputs (stacks of {config['frame_stack']} RGB frames). "
        f"{renders}It was pretrained on the **{spec.get('render_profile', 'paper')}** render profile: an env "
        "with another profile, camera or image size gets a warning."
        + (f"\n\nPin a commit for reproducible runs: `{source.rsplit('@', 1)[0]}@<commit sha>`. The files go to "
           f"the Hugging Face cache and are checked against the sha256 in `{CONFIG_NAME}`; once cached, "
           "`HF_HUB_OFFLINE=1` works." if source.startswith(HUB_PREFIX) else "")
    )


def _build(config: Mapping[str, Any], source: str) -> str:
    spec, training, dataset = pixel_spec(config), config.get("training"), config.get("dataset")
    if not isinstance(training, Mapping) or not isinstance(dataset, Mapping) or not task_name(config):
        return ""
    task, transitions = task_name(config), dataset.get("transitions")
    batch = training.get("batch_size")
    paper = is_paper_scale(config)
    augmentation = pretraining_augmentation(config)
    options = "" if augmentation is Augmentation.CROP else f" --augmentation {augmentation}"
    collect = (f"sb3-vpcpm collect --task {task} --image-size {spec['image_size']} --render-profile "
               f"{spec['render_profile']} --seed 0 --out data/{task}")
    pretrain = (f"sb3-vpcpm pretrain --data data/{task} --objective {objective_name(config)} --out ENCODER "
                f"--iterations {config['iterations']} --batch-size {batch}{options}")
    wall = training.get("wall_time_s")
    where = "a GPU" if str(config.get("device", "")).startswith("cuda") else "a 2-core CPU"
    cost = f" in {wall / 60:.0f} min on {where}" if isinstance(wall, (int, float)) else ""
    scale = ("the paper's scale" if paper else
             f"CPU scale; the paper's: {_thousands(transitions)} iterations at batch {PAPER_BATCH_SIZE}")
    return (
        f"## How it was built ({'paper' if paper else 'CPU'} scale)\n\n"
        f"```bash\n{collect}\n{pretrain}\nsb3-vpcpm probe --encoder ENCODER --data data/{task} --write-card\n```\n\n"
        f"{_thousands(transitions)} random-policy transitions, {config['iterations']} iterations at batch {batch}"
        f"{cost} ({config.get('precision')}; {scale})."
    )


def _probe(config: Mapping[str, Any], source: str) -> str:
    probe = config.get("probe")
    return f"## Probe\n\n{probe_table(probe)}" if isinstance(probe, Mapping) and "r2" in probe else ""


def _metrics(config: Mapping[str, Any], source: str) -> str:
    metrics = (config.get("training") or {}).get("final_metrics") or {}
    rows = [f"| {key} | {value:.4g} |" for key, value in sorted(metrics.items())
            if not key.startswith("time/") and isinstance(value, (int, float))]
    return "## Final training metrics\n\n| metric | value |\n|---|---|\n" + "\n".join(rows) if rows else ""


def _files(config: Mapping[str, Any], source: str) -> str:
    return (
        "## Files\n\n"
        f"- `{WEIGHTS_NAME}`: the encoder's state dict (safetensors, no pickle), sha256 "
        f"`{config.get('weights_sha256')}`, verified on every load\n"
        f"- `{CONFIG_NAME}`: architecture, pixel spec of the pretraining data, objective, dataset, training "
        "settings and probe results; this card is rendered from it\n\n"
        "## License\n\nMIT"
    )


#: The sections of a card, in order: ``(name, render(config, source) -> markdown or "")``.
SECTIONS: tuple[tuple[str, Callable[[Mapping[str, Any], str], str]], ...] = (
    ("summary", _summary),
    ("use", _use),
    ("build", _build),
    ("probe", _probe),
    ("metrics", _metrics),
    ("files", _files),
)


# ---------------------------------------------------------------------------------------------- agent cards
def agent_card_text(config: Mapping[str, Any], source: str) -> str:
    """The ``README.md`` of a shared agent folder: hub metadata (with the evaluation as a model-index
    result), then :data:`AGENT_SECTIONS` in order.

    :param config: the agent's ``config.json`` (``sb3-vpcpm export`` writes one)
    :param source: what its usage lines load, e.g. ``"models/agents/NAME"`` or ``"hub:ORG/NAME@main"``
    """
    body = "\n\n".join(text.strip() for _, render in AGENT_SECTIONS if (text := render(config, source)))
    evaluation = config.get("evaluation") if isinstance(config.get("evaluation"), Mapping) else {}
    results = None
    if isinstance(evaluation.get("mean"), (int, float)) and task_name(config):
        results = [EvalResult(task_type="reinforcement-learning", task_name="reinforcement-learning",
                              dataset_type=f"dm_control/{task_name(config)}", dataset_name=task_name(config),
                              metric_type="mean_reward",
                              metric_value=f"{evaluation['mean']:.2f} +/- {evaluation.get('std', 0.0):.2f}")]
    data = ModelCardData(library_name=LIBRARY_NAME, license="mit", pipeline_tag="reinforcement-learning",
                         tags=[*BASE_TAGS[:-1], "deep-reinforcement-learning", str(config.get("algo")),
                               *_task_tags(config)],
                         model_name=agent_title(config) if results else None, eval_results=results)
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}\n"))


def agent_title(config: Mapping[str, Any]) -> str:
    """``RAD on cartpole-swingup, vpcpm encoder, frozen`` (the encoder's objective where recorded, else its
    label)."""
    encoder = config.get("encoder") if isinstance(config.get("encoder"), Mapping) else {}
    mode = {"finetune": "fine-tuned"}.get(config.get("mode"), config.get("mode"))
    return (f"{str(config.get('algo', 'agent')).upper().replace('DRQ', 'DrQ')} on {task_name(config) or 'pixels'}, "
            f"{encoder.get('objective') or encoder.get('label') or 'scratch'} encoder" + (f", {mode}" if mode else ""))


def _encoder_name(encoder: Mapping[str, Any]) -> str:
    """``vpcpm (cartpole-swingup)``: the objective where the config records it, and the encoder's label."""
    label = encoder.get("label") or "scratch"
    objective = encoder.get("objective")
    return f"{objective} ({label})" if isinstance(objective, str) and objective != label else str(label)


def _training_precision(training: Mapping[str, Any]) -> str:
    """", encoder in fp32, heads in bf16": what the run's ``auto`` precisions resolved to, where its record says."""
    precision = training.get("precision")
    if not isinstance(precision, Mapping) or not all(isinstance(precision.get(k), str) for k in ("encoder", "heads")):
        return ""
    return f", encoder in {precision['encoder']}, heads in {precision['heads']}"


def _projection_end(config: Mapping[str, Any]) -> str:
    """"; projections end with tanh" (or "with their LayerNorm"), where the agent's policy kwargs record it."""
    policy = config.get("policy_kwargs") if isinstance(config.get("policy_kwargs"), Mapping) else {}
    ending = {"tanh": "tanh", "none": "their LayerNorm"}.get(policy.get("output_activation"))
    return f"; projections end with {ending}" if ending else ""


def _agent_summary(config: Mapping[str, Any], source: str) -> str:
    settings = config.get("settings") if isinstance(config.get("settings"), Mapping) else {}
    training = config.get("training") if isinstance(config.get("training"), Mapping) else {}
    encoder = config.get("encoder") if isinstance(config.get("encoder"), Mapping) else {}
    spec = pixel_spec(config)
    rows = [("Task", task_name(config) or "unknown"),
            ("Algorithm", f"{str(config.get('algo')).upper().replace('DRQ', 'DrQ')} (SAC from pixels), "
                          f"batch {settings.get('batch_size')}, heads {settings.get('net_arch')}, "
                          f"lr {settings.get('learning_rate')}"),
            ("Encoder", f"{_encoder_name(encoder)}, "
                        f"{ {'finetune': 'fine-tuned'}.get(config.get('mode'), config.get('mode'))}"
                        + (f" (weights sha256 `{str(encoder['weights_sha256'])[:16]}...`)"
                           if encoder.get("weights_sha256") else "") + _projection_end(config))]
    if spec:
        rows.append(("Pixels", ", ".join(f"{key} {spec[key]}" for key in
                                         ("image_size", "frame_stack", "action_repeat", "camera_id", "render_profile")
                                         if key in spec)))
    steps = training.get("env_steps")
    rows.append(("Training", f"{_thousands(steps)} environment steps, seed {training.get('seed')}"
                 + (f", {duration(training['wall_time_s'])} wall time" if isinstance(
                     training.get("wall_time_s"), (int, float)) else "")
                 # what the recorded time leaves out, where it is known to (a session before checkpoints kept it)
                 + (f" ({training['wall_time_note']})" if isinstance(training.get("wall_time_note"), str) else "")
                 + _training_precision(training)))
    rows.append(("License", "MIT"))
    return (
        f"# {agent_title(config)}\n\n"
        "A Stable-Baselines3 agent trained from pixels on DeepMind Control with "
        "[sb3-vpcpm](https://pypi.org/project/sb3-vpcpm/). Its files are safetensors and JSON: loading it "
        "unpickles nothing.\n\n"
        "| | |\n|---|---|\n" + "\n".join(f"| {label} | {str(value).replace('|', chr(92) + '|')} |"
                                       for label, value in rows)
    )


def _agent_results(config: Mapping[str, Any], source: str) -> str:
    evaluation = config.get("evaluation") if isinstance(config.get("evaluation"), Mapping) else {}
    curve = config.get("curve") if isinstance(config.get("curve"), list) else []
    parts = []
    if isinstance(evaluation.get("mean"), (int, float)):
        returns = ", ".join(f"{r:.1f}" for r in evaluation.get("returns", []))
        versions = evaluation.get("versions") if isinstance(evaluation.get("versions"), Mapping) else {}
        where = ", ".join(part for part in (
            evaluation.get("device") and f"on {evaluation['device']}",
            evaluation.get("encoder_precision") and f"encoder in {evaluation['encoder_precision']}",
            evaluation.get("mujoco_gl") and f"MUJOCO_GL={evaluation['mujoco_gl']}",
            ", ".join(f"{k} {v}" for k, v in versions.items() if v)) if part)
        parts.append(
            f"**{evaluation['mean']:.1f} ± {evaluation.get('std', 0.0):.1f}** over {evaluation.get('episodes')} "
            f"episodes: deterministic actions (the mean of the policy), one env seeded with "
            f"{evaluation.get('env_seed')}, its episodes one after another (returns {returns})"
            + (f"; {where}." if where else "."))
        reference = config.get("evaluation_float32")
        if isinstance(reference, Mapping) and isinstance(reference.get("mean"), (int, float)):
            parts.append(f"The weights ship in {agent_format.agent_weights_dtype(config)} (loaded as float32); the "
                         f"same episodes with the weights as trained, in float32: {reference['mean']:.1f} ± "
                         f"{reference.get('std', 0.0):.1f}.")
        fp32 = config.get("evaluation_fp32")
        if isinstance(fp32, Mapping) and isinstance(fp32.get("mean"), (int, float)) and \
                evaluation.get("encoder_precision") != "fp32":
            parts.append(f"With the encoder in fp32, what any x86-64 CPU reproduces (bf16 rounds otherwise on each "
                         f"kind of CPU, and is emulated on one without it), the same episodes: {fp32['mean']:.1f} ± "
                         f"{fp32.get('std', 0.0):.1f}.")
    if curve:
        rows = [f"| {_thousands(row['env_steps'])} | {row['mean']:.1f} ± {row['std']:.1f} | {row.get('episodes')} |"
                for row in curve]
        training = config.get("training") if isinstance(config.get("training"), Mapping) else {}
        parts.append("Evaluations during training (deterministic, on an env seeded with "
                     f"{training.get('eval_env_seed')}):"
                     "\n\n| environment steps | return | episodes |\n|---:|---:|---:|\n" + "\n".join(rows))
    published = _published_line(config)
    if published:
        parts.append(published)
    files = config.get("files") if isinstance(config.get("files"), Mapping) else {}
    if agent_format.CURVES_NAME in files:
        parts.append(f"![learning curve]({agent_format.CURVES_NAME})")
    if agent_format.EPISODE_NAME in files:
        parts.append(f"![one evaluation episode]({agent_format.EPISODE_NAME})")
    return "## Results\n\n" + "\n\n".join(parts) if parts else ""


def _published_line(config: Mapping[str, Any]) -> str:
    """The published results of the agent's algorithm on its task at its training steps, for comparison."""
    training = config.get("training") if isinstance(config.get("training"), Mapping) else {}
    task, steps = task_name(config), training.get("env_steps")
    if task is None or not isinstance(steps, int):
        return ""
    by_source: dict[str, list[str]] = {}
    for reference in references_for({str(config.get("algo"))}, {task}, [steps]):
        value = reference.text(task, steps)
        if value is not None:
            by_source.setdefault(reference.source, []).append(f"{reference.label} {value}")
    cells = [f"{', '.join(values)} ({source})" for source, values in by_source.items()]
    return (f"Published results on {task} at {_thousands(steps)} environment steps, for comparison: "
            + "; ".join(cells) + ".") if cells else ""


def _agent_use(config: Mapping[str, Any], source: str) -> str:
    sac = "RAD" if config.get("algo") == "rad" else "DrQ"
    evaluation = config.get("evaluation") if isinstance(config.get("evaluation"), Mapping) else {}
    recorded = isinstance(evaluation.get("episodes"), int) and isinstance(evaluation.get("env_seed"), int)
    protocol = f" --episodes {evaluation['episodes']} --seed {evaluation['env_seed']}" if recorded else ""
    if recorded and isinstance(evaluation.get("device"), str):  # auto would pick a GPU where there is one
        protocol += f" --device {evaluation['device'].split(':')[0]}"
    again = "plays the evaluation above again (the same episodes)" if recorded else "measures it"
    return (
        "## Use it\n\n"
        "```python\n"
        "from sb3_vpcpm import load_agent, make_dmc_env\n\n"
        f'model = load_agent("{source}")  # a ready {sac}, no pickle\n'
        f"env = {env_call(config)}\n"
        "obs, _ = env.reset(seed=0)\n"
        "action, _ = model.predict(obs, deterministic=True)\n"
        "```\n\n"
        f"`sb3-vpcpm evaluate {source}{protocol} --video episode.gif` {again} and writes a GIF. "
        + ("`load_agent(..., env=env)` continues training (the critics are included; the optimizer states and the "
           "replay buffer are not)." if agent_format.agent_has_critics(config) else
           "This folder holds the actor only: it acts, and `load_agent(..., env=env)` is refused (no critics to "
           "continue training with).")
        + _referenced_encoder_line(config)
        + (f"\n\nPin a commit for reproducible runs: `{source.rsplit('@', 1)[0]}@<commit sha>`; every file is "
           f"checked against the sha256 in `{CONFIG_NAME}`, and once cached, `HF_HUB_OFFLINE=1` works."
           if source.startswith(HUB_PREFIX) else "")
    )


def _referenced_encoder_line(config: Mapping[str, Any]) -> str:
    if agent_format.agent_encoder_weights(config) != "referenced":
        return ""
    reference = agent_format.agent_encoder_reference(config)
    return (f"\n\nThe frozen encoder is not in this folder: it loads from the encoder artifact "
            f"`{reference.get('source')}`, whose weights must have the sha256 the agent was trained with "
            f"(`{reference.get('sha256')}`).")


def _agent_files(config: Mapping[str, Any], source: str) -> str:
    files = config.get("files") if isinstance(config.get("files"), Mapping) else {}
    parts = ["actor", *(("critics", "target critics") if agent_format.agent_has_critics(config) else ()),
             *(("encoder",) if agent_format.agent_encoder_weights(config) == "stored" else ())]
    what = {agent_format.POLICY_NAME: f"the policy's state dict: {', '.join(parts)}, in "
                                      f"{agent_format.agent_weights_dtype(config)}",
            agent_format.CURVES_NAME: "the learning curve", agent_format.EPISODE_NAME: "one evaluation episode"}
    rows = [f"- `{name}`: {what.get(name, 'a file')}, sha256 `{digest}`" for name, digest in sorted(files.items())]
    return ("## Files\n\n" + "\n".join(rows) + f"\n- `{CONFIG_NAME}`: algorithm, effective settings, policy kwargs, "
            "spaces, pixel spec, encoder, training and evaluation records; this card is rendered from it\n\n"
            "## License\n\nMIT")


#: The sections of an agent's card, in order.
AGENT_SECTIONS: tuple[tuple[str, Callable[[Mapping[str, Any], str], str]], ...] = (
    ("summary", _agent_summary),
    ("results", _agent_results),
    ("use", _agent_use),
    ("files", _agent_files),
)


# ---------------------------------------------------------------------------------------------- probe table
def probe_table(probe: Mapping[str, Any]) -> str:
    """Markdown table of a probe record (``ProbeResult.to_dict()``): held-out R^2 per state dimension, encoder
    against the random encoder, the means, and how it was measured."""
    r2, randoms = probe["r2"], probe.get("random_r2")
    names = probe.get("state_names") or [f"state[{i}]" for i in range(len(r2))]
    baseline = randoms is not None
    rows = ["| state | encoder R^2 |" + (" random R^2 |" if baseline else ""),
            "|---|---:|" + ("---:|" if baseline else "")]
    for i, name in enumerate(names):
        rows.append(f"| {name} | {_fmt(r2[i])} |" + (f" {_fmt(randoms[i])} |" if baseline else ""))
    rows.append(f"| **mean** | **{_fmt(probe.get('r2_mean'))}** |"
                + (f" **{_fmt(probe.get('random_r2_mean'))}** |" if baseline else ""))
    data = probe.get("dataset_task") or "the dataset"
    if probe.get("dataset_fingerprint"):
        data += f" (fingerprint `{str(probe['dataset_fingerprint'])[:16]}`)"
    alphas = f"alpha {probe.get('alpha'):g}" + (
        "" if probe.get("random_alpha") is None else f" (random {probe['random_alpha']:g})")
    n_train, n_test = len(probe.get("train_episodes") or []), len(probe.get("test_episodes") or [])
    return "\n".join(rows) + (
        f"\n\nRidge probe ({alphas}, {probe.get('alpha_selection')}) from frozen features of {probe.get('image_size')}x"
        f"{probe.get('image_size')} center crops of {probe.get('render_size')}x{probe.get('render_size')} frames, "
        f"stacks of {probe.get('frame_stack')}, to the true state; fitted on {n_train} episodes "
        f"({probe.get('n_train_frames')} frames) of {data}, R^2 on {n_test} held-out episodes "
        f"({probe.get('n_test_frames')} frames).\n"
    )


def probe_summary(probe: Any) -> str | None:
    """One line: the probe's mean R^2 against the random encoder's (None without a probe)."""
    if not isinstance(probe, Mapping) or not isinstance(probe.get("r2_mean"), (int, float)):
        return None
    random = probe.get("random_r2_mean")
    versus = f" vs {random:.3f} for a random encoder of the same architecture" if isinstance(random, float) else ""
    return f"{probe['r2_mean']:.3f}{versus} (mean over state dimensions, ridge probe on held-out episodes)"


# ---------------------------------------------------------------------------------------------- models/ index
def index_row(folder_name: str, config: Mapping[str, Any]) -> str:
    """The row of a shipped encoder in ``models/README.md``."""
    spec, training, probe = pixel_spec(config), config["training"], config["probe"]
    device = "GPU" if str(config["device"]).startswith("cuda") else "CPU (2 cores)"
    augmentation = pretraining_augmentation(config)
    data = (f"{_thousands(config['dataset']['transitions'])} random transitions, {spec['image_size']}x"
            f"{spec['image_size']}, {spec['render_profile']} profile, {augmentation}")
    scale = "paper" if is_paper_scale(config) else "CPU"
    return (f"| [`{folder_name}`]({folder_name}/README.md) | {objective_name(config)} | {data} | "
            f"{config['iterations']} x {training['batch_size']} ({scale} scale) | {device}, {config['precision']}, "
            f"{training['wall_time_s'] / 60:.0f} min | **{probe['r2_mean']:.3f}** / {probe['random_r2_mean']:.3f} |")


# ---------------------------------------------------------------------------------------------- config readers
def pixel_spec(config: Mapping[str, Any]) -> dict[str, Any]:
    spec = config.get("pixel_spec")
    return dict(spec) if isinstance(spec, Mapping) else {}


def task_name(config: Mapping[str, Any]) -> str | None:
    spec = pixel_spec(config)
    return f"{spec['domain']}-{spec['task']}" if spec.get("domain") and spec.get("task") else None


def objective_name(config: Mapping[str, Any]) -> str:
    objective = config.get("objective", "unknown")
    return str(objective.get("name", "unknown") if isinstance(objective, Mapping) else objective)


def pretraining_augmentation(config: Mapping[str, Any]) -> Augmentation | str:
    """How the pretraining views were cut (``training.augmentation.name``: ``random_crop``, RAD's and the default,
    ``random_shift``, DrQ's, or ``none``); a name this version does not know (a newer one's) as it is written, for
    the card shows what the file says."""
    training = config.get("training") if isinstance(config.get("training"), Mapping) else {}
    augmentation = training.get("augmentation") if isinstance(training.get("augmentation"), Mapping) else {}
    name = augmentation.get("name", Augmentation.CROP)
    try:
        return parse_augmentation(name)
    except ValueError:
        return str(name)


def shipped_name(config: Mapping[str, Any]) -> str:
    """The folder name of a shipped encoder: ``<domain>-<task>``, with ``-drq`` for DrQ-matched (shift) ones."""
    return (task_name(config) or "encoder") + ("-drq" if pretraining_augmentation(config) is Augmentation.SHIFT
                                               else "")


def is_paper_scale(config: Mapping[str, Any]) -> bool:
    """Batch 512 and at least as many iterations as transitions (Algorithm 1 of the paper)."""
    training, dataset = config.get("training") or {}, config.get("dataset") or {}
    transitions = dataset.get("transitions") if isinstance(dataset, Mapping) else None
    return (training.get("batch_size") == PAPER_BATCH_SIZE and isinstance(transitions, int)
            and int(config.get("iterations") or 0) >= transitions)


def env_call(config: Mapping[str, Any]) -> str:
    """``make_dmc_env(...)`` with the arguments that reproduce the pretraining data's pixels."""
    spec = pixel_spec(config)
    if not spec.get("domain") or not spec.get("task"):
        return 'make_dmc_env("cartpole", "swingup")'
    defaults = {"image_size": 84, "frame_stack": 3, "render_profile": "paper",
                "action_repeat": default_action_repeat(spec["domain"]), "camera_id": default_camera_id(spec["domain"])}
    extra = "".join(f", {key}={json.dumps(spec[key])}" for key, default in defaults.items()
                    if key in spec and spec[key] != default)
    return f'make_dmc_env("{spec["domain"]}", "{spec["task"]}"{extra})'


def _facts(config: Mapping[str, Any]) -> list[tuple[str, str]]:
    spec = pixel_spec(config)
    architecture = config.get("architecture", {})
    training = config.get("training") if isinstance(config.get("training"), Mapping) else {}
    shape = "x".join(str(size) for size in architecture.get("observation_shape", []))
    rows = [("Task", task_name(config) or "unknown")]
    if spec:
        rows.append(("Pixels", ", ".join(f"{key} {spec[key]}" for key in
                                         ("image_size", "frame_stack", "action_repeat", "camera_id", "render_profile")
                                         if key in spec)))
    rows.append(("Encoder", f"input {shape} uint8 frames, {architecture.get('features_dim')} features, "
                            f"{architecture.get('n_layers')} conv layers x {architecture.get('n_filters')} filters"))
    rows.append(("Objective", objective_name(config)))
    augmentation = training.get("augmentation")
    if isinstance(augmentation, Mapping):
        rows.append(("Augmentation", ", ".join(f"{k} {v}" for k, v in augmentation.items() if k != "views")))
    dataset = config.get("dataset")
    if isinstance(dataset, Mapping):
        parts = [f"{key} {dataset[key]}" for key in ("transitions", "task") if key in dataset]
        if dataset.get("fingerprint"):
            parts.append(f"fingerprint {str(dataset['fingerprint'])[:16]}")
        rows.append(("Data", ", ".join(parts)))
    for label, value in (("Iterations", config.get("iterations")), ("Batch size", training.get("batch_size")),
                         ("Learning rate", training.get("lr")), ("Seed", training.get("seed"))):
        if value is not None:
            rows.append((label, str(value)))
    device, name = config.get("device"), training.get("device_name")
    if device is not None:
        rows.append(("Hardware", f"{device} ({name})" if name and name != device else str(device)))
    if isinstance(training.get("wall_time_s"), (int, float)):
        rows.append(("Wall time", f"{training['wall_time_s'] / 60:.0f} min"))
    dtype = config.get("weights_dtype")
    stored = f"weights stored as {dtype}" + ("" if dtype == "float32" else " (cast to float32 when loaded)")
    precision = config.get("precision")
    rows.append(("Precision", f"trained in {precision}, {stored}" if precision else stored))
    rows.append(("Probe R^2", probe_summary(config.get("probe")) or "not measured (`sb3-vpcpm probe`)"))
    rows.append(("License", "MIT"))
    return [(label, value.replace("|", "\\|")) for label, value in rows]


def _task_tags(config: Mapping[str, Any]) -> list[str]:
    spec = pixel_spec(config)
    return [tag for tag in (spec.get("domain"), task_name(config)) if tag]


def duration(seconds: float) -> str:
    """``45 s``, ``12 min`` or ``2.5 h``."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def _thousands(n: Any) -> str:
    if not isinstance(n, int):
        return str(n)
    return f"{n // 1000}k" if n % 1000 == 0 and n else f"{n:,}"


def _fmt(value: Any) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.3f}"
