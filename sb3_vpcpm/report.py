"""Aggregate evaluation CSVs of several runs into the paper's table and learning curves.

A run is a folder holding ``eval.csv`` (written by :class:`~sb3_vpcpm.callbacks.PaperEvalCallback`) and
``run.json`` (task, algo, mode, encoder label, seed; written by ``sb3-vpcpm train``). Runs with the same
task and label are seeds of one configuration: at each environment step, the score of a seed is its
mean evaluation return and the table reports mean ± std over seeds (the paper's Table 2 format).
"""

from __future__ import annotations

import io
import os
import re
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_vpcpm.callbacks import read_eval_csv
from sb3_vpcpm.errors import AlreadyExistsError, InvalidRecordError, NotFoundError
from sb3_vpcpm.fileio import atomic_write_bytes, atomic_write_text, read_record
from sb3_vpcpm.published import ALGOS, REFERENCES, Reference, references_for
from sb3_vpcpm.run_format import RUN_FILE


@dataclass
class RunResult:
    path: Path
    task: str
    label: str
    seed: int
    env_steps: np.ndarray
    means: np.ndarray
    #: std over the evaluation episodes of each row (what a single seed's "±" is)
    stds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    meta: dict[str, Any] = field(default_factory=dict)


def run_label(meta: dict[str, Any]) -> str:
    """``"RAD frozen vpcpm"``-style label of a run from its ``run.json``."""
    if "label" in meta:
        return str(meta["label"])
    parts = [str(meta.get("algo", "?")).upper(), str(meta.get("mode", "")), str(meta.get("encoder_label", ""))]
    return " ".join(p for p in parts if p)


def find_runs(paths: list[str | os.PathLike[str]]) -> list[RunResult]:
    """Every run under ``paths`` (a run folder itself, or folders containing runs, searched recursively)."""
    results = []
    for root in paths:
        root = Path(root)
        if not root.exists():
            raise NotFoundError(f"No run folder at {root}")
        candidates = [root] if (root / "eval.csv").exists() else sorted(p.parent for p in root.rglob("eval.csv"))
        for run_dir in candidates:
            meta_path = run_dir / RUN_FILE
            try:
                meta = read_record(meta_path) if meta_path.exists() else {}
            except ValueError as exc:
                raise InvalidRecordError(
                    f"{meta_path} is not valid JSON ({exc}); restore it from the run, or leave its "
                    "folder out.") from None
            if not isinstance(meta, dict):
                raise InvalidRecordError(
                    f"{meta_path} holds a JSON {type(meta).__name__}, not a run's record; restore it "
                    "from the run, or leave its folder out.")
            rows = read_eval_csv(run_dir / "eval.csv")
            if not rows:
                continue
            results.append(RunResult(
                path=run_dir,
                task=str(meta.get("task", "unknown")),
                label=run_label(meta) or run_dir.name,
                seed=int(meta.get("seed", 0)),
                env_steps=np.array([r["env_steps"] for r in rows]),
                means=np.array([r["mean"] for r in rows]),
                stds=np.array([r["std"] for r in rows]),
                episodes=np.array([len(r["returns"]) for r in rows]),
                meta=meta,
            ))
    if not results:
        raise NotFoundError(f"No evaluations under {', '.join(map(str, paths))} (an eval.csv with at least one "
                                "row); pass run folders of sb3-vpcpm train, or folders holding them.")
    return results


def run_algo(result: RunResult) -> str:
    """The run's algorithm: its ``run.json``'s ``algo``, else the word its label starts with if that names an
    algorithm with published results (``"RAD+VPCPM"``, ``"drq-finetune"``); ``""`` if neither says."""
    if result.meta.get("algo"):
        return str(result.meta["algo"]).lower()
    word = re.match(r"[a-z]*", result.label.lower()).group()
    return word if word in ALGOS else ""


def _references(results: list[RunResult], at_steps: list[int]) -> list[Reference]:
    """The references of the table's columns (published at one of ``at_steps`` for one of the runs' tasks)."""
    return references_for({run_algo(r) for r in results}, {r.task for r in results}, at_steps)


def _plotted_references(results: list[RunResult], task: str) -> list[tuple[Reference, list[int]]]:
    """The references a task's panel draws, with their steps: those of the algorithms run on the task, published
    for it at steps within its runs' range."""
    runs = [r for r in results if r.task == task]
    last = max(int(r.env_steps.max()) for r in runs)
    steps = sorted({step for ref in REFERENCES for step in ref.returns if step <= last})
    return [(ref, [s for s in steps if ref.at(task, s) is not None])
            for ref in references_for({run_algo(r) for r in runs}, {task}, steps)]


def _group(results: list[RunResult]) -> dict[tuple[str, str], list[RunResult]]:
    groups: dict[tuple[str, str], list[RunResult]] = defaultdict(list)
    for result in results:
        groups[(result.task, result.label)].append(result)
    return dict(groups)


def score_at(result: RunResult, env_steps: int) -> float:
    """The run's mean return at the last evaluation at or before ``env_steps``; NaN if the run has no evaluation
    there or has not reached ``env_steps`` yet (an unfinished run does not count as a score at that step)."""
    if result.env_steps.max() < env_steps:
        return float("nan")
    mask = result.env_steps <= env_steps
    return float(result.means[mask][-1]) if mask.any() else float("nan")


def _cell(runs: list[RunResult], step: int) -> str:
    """``mean ± std over seeds (n seeds)``; with one seed, ``mean ± std over its episodes (1 seed, k episodes)``."""
    scores = np.array([score_at(r, step) for r in runs])
    done = [r for r, score in zip(runs, scores) if not np.isnan(score)]
    scores = scores[~np.isnan(scores)]
    if not len(scores):
        return "–"
    if len(scores) == 1:
        run = done[0]
        row = np.flatnonzero(run.env_steps <= step)[-1]
        if len(run.stds) > row:
            return f"{scores[0]:.0f} ± {run.stds[row]:.0f} (1 seed, {int(run.episodes[row])} episodes)"
    return f"{scores.mean():.0f} ± {scores.std():.0f} ({len(scores)} seeds)"


def summary_table(results: list[RunResult], at_steps: list[int], references: bool = True) -> str:
    """Markdown table: one row per task and step, one column per configuration, ``mean ± std (n seeds)``
    (std over seeds; with a single seed, the std over its evaluation episodes, labelled so).

    :param references: add a column for each published result of the runs' algorithms at these tasks and steps
        (:data:`sb3_vpcpm.published.REFERENCES`: the paper's Table 2, state SAC), ``–`` where it has no entry
    """
    groups = _group(results)
    labels = sorted({label for _, label in groups})
    tasks = sorted({task for task, _ in groups})
    published = _references(results, at_steps) if references else []
    header = "| task | env steps | " + " | ".join(labels + [ref.label for ref in published]) + " |"
    lines = [header, "|" + "---|" * (2 + len(labels) + len(published))]
    for task in tasks:
        for step in at_steps:
            cells = [_cell(groups.get((task, label), []), step) for label in labels]
            cells += [ref.text(task, step) or "–" for ref in published]
            lines.append(f"| {task} | {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seed_table(results: list[RunResult], at_steps: list[int]) -> str:
    """Markdown table: one row per run (its folder, task, configuration and seed), its score at each of
    ``at_steps`` (the mean return of its evaluation there, ``–`` before the run got there) and its wall time
    (``run.json``'s ``wall_time_s``, where recorded)."""
    header = "| run | task | configuration | seed | " + " | ".join(f"{step:,}" for step in at_steps) + " | wall time |"
    lines = [header, "|" + "---|" * (5 + len(at_steps))]
    for r in sorted(results, key=lambda r: (r.task, r.label, r.seed, str(r.path))):
        scores = [score_at(r, step) for step in at_steps]
        wall = r.meta.get("wall_time_s")
        lines.append(f"| `{r.path}` | {r.task} | {r.label} | {r.seed} | "
                     + " | ".join("–" if np.isnan(v) else f"{v:.1f}" for v in scores)
                     + f" | {f'{wall / 60:.0f} min' if isinstance(wall, (int, float)) else '–'} |")
    return "\n".join(lines)


def curves(results: list[RunResult]) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per (task, label): env steps shared by all its seeds, mean and std over seeds."""
    out = {}
    for key, runs in _group(results).items():
        steps = sorted(set.intersection(*(set(r.env_steps.tolist()) for r in runs)))
        scores = np.array([[r.means[list(r.env_steps).index(s)] for s in steps] for r in runs])
        out[key] = (np.array(steps), scores.mean(axis=0), scores.std(axis=0))
    return out


def plot_curves(results: list[RunResult], out: str | os.PathLike[str], title: str | None = None,
                references: bool = True) -> Path:
    """Learning curves (mean ± 1 std over seeds), one panel per task, one line per configuration; with
    ``references``, the published results of the runs' algorithms within the runs' steps as points with ± 1 std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex
    from matplotlib.ticker import FuncFormatter

    data = curves(results)
    tasks = sorted({task for task, _ in data})
    # one colour per configuration in every panel (a panel missing one must not shift the others'), none of them
    # a published result's
    taken = {to_hex(ref.color) for ref in REFERENCES}
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    palette = [c for c in cycle if to_hex(c) not in taken] or cycle
    colour = {label: palette[i % len(palette)] for i, label in enumerate(sorted({label for _, label in data}))}
    seeds = {key: len(runs) for key, runs in _group(results).items()}
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for (t, label), (steps, mean, std) in sorted(data.items()):
            if t != task:
                continue
            n = seeds[(t, label)]
            ax.plot(steps, mean, color=colour[label], label=f"{label} ({n} seed{'s' if n > 1 else ''})")
            ax.fill_between(steps, mean - std, mean + std, color=colour[label], alpha=0.2)
        plotted = _plotted_references(results, task) if references else []
        for i, (ref, steps) in enumerate(plotted):
            # side by side around their step (1% of it apart), so that overlapping error bars stay readable
            x = [step * (1 + 0.01 * (i - (len(plotted) - 1) / 2)) for step in steps]
            y, err = zip(*(ref.at(task, step) for step in steps))
            yerr = None if all(e is None for e in err) else [e or 0.0 for e in err]
            ax.errorbar(x, y, yerr=yerr, fmt=ref.marker, color=ref.color, markersize=6, capsize=3,
                        linestyle="none", label=ref.label)
        ax.set_title(task)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.set_xlabel("environment steps")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image = io.BytesIO()
    fig.savefig(image, format=out.suffix.lstrip(".") or "png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(out, image.getvalue())
    return out


def build_report(run_paths: list[str | os.PathLike[str]], out_dir: str | os.PathLike[str],
                 at_steps: list[int] | None = None, references: bool = True) -> tuple[Path, Path]:
    """Write ``results.md`` (the table over seeds, then each run's scores) and ``curves.png`` into ``out_dir``;
    return both paths.

    :param references: show the published results of the runs' algorithms (the paper's Table 2, state SAC)
        next to the runs, in the table and the curves, where the published tables have the tasks and steps
    """
    out_dir = Path(out_dir)
    own_run = [Path(p).resolve() for p in run_paths] == [out_dir.resolve()]  # a run's own report, by train
    for name in (RUN_FILE, "config.json"):
        if (out_dir / name).is_file() and not (own_run and name == RUN_FILE):
            raise AlreadyExistsError(
                f"{out_dir} holds {name}: it is a run folder or an artifact, and a report there would replace its "
                "own results.md and curves.png; choose another out_dir (--out), e.g. a new folder.")
    results = find_runs(run_paths)
    if at_steps is None:
        at_steps = sorted({int(max(r.env_steps.max() for r in results))})
    last = int(max(r.env_steps.max() for r in results))
    beyond = [step for step in at_steps if step > last]
    if beyond:  # their rows would be dashes only
        warnings.warn(f"No run reached {', '.join(map(str, beyond))} environment steps (the furthest evaluation is "
                      f"at {last}); their rows are empty.", stacklevel=2)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = summary_table(results, at_steps, references=references)
    shown = {ref.label for ref in _references(results, at_steps)} | {
        ref.label for task in {r.task for r in results} for ref, _ in _plotted_references(results, task)}
    sources = "".join(f"\n- {ref.label}: {ref.source}" for ref in REFERENCES if references and ref.label in shown)
    if sources:
        sources = ("\n\nPublished results next to the runs (in the table where they have the row's step, on the "
                   "curves within the runs' steps):" + sources)
    md = out_dir / "results.md"
    atomic_write_text(md, "# Results\n\nEpisode return at each step: mean ± std over seeds (number of seeds); a "
                          f"single seed shows the std over its evaluation episodes.{sources}\n\n{table}\n\n"
                          "![learning curves](curves.png)\n\n## Runs\n\nEach run's score (the mean return of its "
                          "evaluation at the step) and wall time:\n\n"
                          f"{seed_table(results, at_steps)}\n")
    png = plot_curves(results, out_dir / "curves.png", references=references)
    return md, png
