import csv
import json

import numpy as np
import pytest

from sb3_vpcpm.callbacks import EVAL_FIELDS, read_eval_csv
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.report import build_report, curves, find_runs, score_at, seed_table, summary_table


def _fake_run(folder, task, label, seed, means, step=10_000):
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"task": task, "label": label, "seed": seed}))
    with open(folder / "eval.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*EVAL_FIELDS, "return_0", "return_1"])
        for i, mean in enumerate(means):
            writer.writerow([i * step, i * step // 8, mean, 1.0, mean - 1, mean + 1])


@pytest.fixture
def runs(tmp_path):
    for seed, offset in enumerate([0.0, 10.0, 20.0]):
        _fake_run(tmp_path / f"vpcpm_s{seed}", "cartpole-swingup", "RAD frozen vpcpm", seed,
                  [100 + offset, 300 + offset, 500 + offset])
        _fake_run(tmp_path / f"random_s{seed}", "cartpole-swingup", "RAD frozen random", seed,
                  [100 + offset, 150 + offset, 200 + offset])
    return tmp_path


def test_read_eval_csv_keeps_each_return(runs):
    rows = read_eval_csv(runs / "vpcpm_s0" / "eval.csv")
    assert [r["env_steps"] for r in rows] == [0, 10_000, 20_000]
    assert rows[1]["returns"] == [299.0, 301.0]


def test_table_is_mean_and_std_over_seeds(runs):
    results = find_runs([runs])
    assert len(results) == 6
    table = summary_table(results, [20_000])
    # seeds score 500, 510, 520 -> mean 510, population std 8.16
    assert "510 ± 8 (3 seeds)" in table
    assert "210 ± 8 (3 seeds)" in table
    assert table.splitlines()[0] == "| task | env steps | RAD frozen random | RAD frozen vpcpm |"


def test_score_at_uses_last_evaluation_before_the_step(runs):
    result = next(r for r in find_runs([runs]) if r.path.name == "vpcpm_s1")
    assert score_at(result, 15_000) == 310.0
    assert np.isnan(score_at(result, -1))
    assert np.isnan(score_at(result, 30_000)), "a run that stopped at 20k has no score at 30k"


def test_curves_and_files(runs, tmp_path):
    data = curves(find_runs([runs]))
    steps, mean, std = data[("cartpole-swingup", "RAD frozen vpcpm")]
    np.testing.assert_array_equal(steps, [0, 10_000, 20_000])
    np.testing.assert_allclose(mean, [110, 310, 510])
    np.testing.assert_allclose(std, np.std([0, 10, 20]))
    md, png = build_report([runs], tmp_path / "report", at_steps=[10_000, 20_000])
    assert "310 ± 8 (3 seeds)" in md.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"No evaluations under .*pass run folders of sb3-vpcpm train"):
        find_runs([tmp_path])


@pytest.mark.parametrize(("file", "text", "message"), [
    ("eval.csv", "garbage\n1\n", r"eval\.csv, line 2, is not an evaluation CSV of sb3-vpcpm train \(no 'env_steps'"),
    ("eval.csv", None, r"eval\.csv, line 3, .*could not convert string to float: 'abc'"),
    ("run.json", "{'task': 1}", r"run\.json is not valid JSON"),
    ("run.json", "[]", r"run\.json holds a JSON list, not a run's record"),
])
def test_a_damaged_run_file_is_named(runs, file, text, message):
    path = runs / "vpcpm_s1" / file
    path.write_text(text if text is not None else path.read_text().replace(",310.0,", ",abc,"))
    with pytest.raises(VPCPMError, match=message):
        find_runs([runs])


def test_steps_no_run_reached_are_a_warning(runs, tmp_path):
    with pytest.warns(UserWarning, match="No run reached 50000 environment steps .*at 20000"):
        build_report([runs], tmp_path / "report", at_steps=[20_000, 50_000])


def test_one_seed_shows_the_std_over_its_episodes(tmp_path):
    _fake_run(tmp_path / "one", "cartpole-swingup", "RAD finetune scratch", 0, [100.0, 210.0])
    table = summary_table(find_runs([tmp_path]), [10_000])
    # returns 209 and 211: std over the two episodes is 1, not the "± 0" of a single seed
    assert "210 ± 1 (1 seed, 2 episodes)" in table


def test_published_results_of_the_runs_algorithm_sit_next_to_them(tmp_path):
    for seed in range(2):
        _fake_run(tmp_path / f"rad_s{seed}", "cartpole-swingup", "RAD frozen vpcpm", seed, [0, 300, 400 + seed],
                  step=50_000)
    results = find_runs([tmp_path])
    table = summary_table(results, [50_000, 100_000]).splitlines()
    assert table[0] == "| task | env steps | RAD frozen vpcpm | Table 2 RAD | Table 2 RAD+VPCPM | state SAC |"
    # the paper has no 50k column; at 100k: Table 2's RAD and RAD+VPCPM, the CURL paper's state SAC (no std)
    assert table[2] == "| cartpole-swingup | 50,000 | 300 ± 0 (2 seeds) | – | – | – |"
    assert table[3] == "| cartpole-swingup | 100,000 | 400 ± 0 (2 seeds) | 454 ± 155 | 798 ± 42 | 835 |"
    assert "Table 2" not in summary_table(results, [100_000], references=False)
    md, _ = build_report([tmp_path], tmp_path / "report", at_steps=[100_000], references=True)
    assert "- Table 2 RAD+VPCPM: VPCPM paper, Table 2, 5 seeds: VPCPM encoder, fine-tuned" in md.read_text()


def test_published_results_follow_the_algorithm_task_and_steps(tmp_path):
    _fake_run(tmp_path / "drq", "walker-walk", "DrQ finetune scratch", 0, [0, 100, 200], step=250_000)
    _fake_run(tmp_path / "balance", "cartpole-balance", "DrQ finetune scratch", 0, [0, 100, 200], step=250_000)
    table = summary_table(find_runs([tmp_path]), [500_000]).splitlines()
    assert table[0] == "| task | env steps | DrQ finetune scratch | Table 2 DrQ | Table 2 DrQ+VPCPM |", \
        "RAD's columns are not shown for DrQ runs, nor state SAC where it has no entry (500k)"
    assert table[2] == "| cartpole-balance | 500,000 | 200 ± 1 (1 seed, 2 episodes) | – | – |"
    assert table[3] == "| walker-walk | 500,000 | 200 ± 1 (1 seed, 2 episodes) | 921 ± 45 | 960 ± 10 |"
    _, png = build_report([tmp_path / "balance"], tmp_path / "report", at_steps=[500_000])
    assert "Table 2" not in (tmp_path / "report" / "results.md").read_text(), "no published result for the task"
    assert png.is_file()


def test_published_results_cover_the_papers_six_tasks():
    from sb3_vpcpm.envs import PAPER_TASKS
    from sb3_vpcpm.published import REFERENCES

    tasks = {f"{domain}-{task}" for domain, task in PAPER_TASKS}
    for reference in REFERENCES:
        for steps, returns in reference.returns.items():
            assert set(returns) == tasks, (reference.label, steps)
    rad = next(r for r in REFERENCES if r.label == "Table 2 RAD+VPCPM")
    assert rad.at("ball_in_cup-catch", 100_000) == (918.0, 25.0) and rad.at("finger-spin", 500_000) == (985.0, 15.0)


def test_report_command_leaves_the_published_results_out_when_asked(tmp_path):
    from click.testing import CliRunner

    from sb3_vpcpm.cli import main

    _fake_run(tmp_path / "runs" / "rad", "cartpole-swingup", "RAD frozen vpcpm", 0, [0, 300, 400], step=50_000)
    runner = CliRunner()
    shown = runner.invoke(main, ["report", str(tmp_path / "runs"), "--out", str(tmp_path / "a"), "--at", "100000"])
    assert shown.exit_code == 0, shown.output
    assert "| 454 ± 155 | 798 ± 42 | 835 |" in shown.output
    left_out = runner.invoke(main, ["report", str(tmp_path / "runs"), "--out", str(tmp_path / "b"), "--at", "100000",
                                    "--no-references"])
    assert left_out.exit_code == 0, left_out.output
    assert "Table 2" not in (tmp_path / "b" / "results.md").read_text()


def test_the_curves_draw_each_tasks_published_results_within_its_runs_steps(tmp_path, monkeypatch):
    import matplotlib.axes

    drawn = []
    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar",
                        lambda ax, x, y, **kw: drawn.append((ax.get_title() or None, kw["label"], list(x), list(y))))
    # RAD on cartpole to 500k, DrQ on walker to 100k, a task the paper does not have
    _fake_run(tmp_path / "rad", "cartpole-swingup", "RAD frozen vpcpm", 0, [0, 100, 200], step=250_000)
    _fake_run(tmp_path / "drq", "walker-walk", "DrQ+VPCPM finetune", 0, [0, 100, 200], step=50_000)
    _fake_run(tmp_path / "other", "cartpole-balance", "RAD frozen vpcpm", 0, [0, 100, 200], step=50_000)
    md, _ = build_report([tmp_path], tmp_path / "report", at_steps=[50_000])
    by_label = {}
    for _, label, x, y in drawn:
        by_label.setdefault(label, []).append((x, y))
    # one panel each: cartpole (RAD's two columns at 100k and 500k, state SAC at 100k), walker (DrQ's, at 100k)
    assert sorted(by_label) == ["Table 2 DrQ", "Table 2 DrQ+VPCPM", "Table 2 RAD", "Table 2 RAD+VPCPM", "state SAC"]
    assert by_label["Table 2 RAD"][0][1] == [454.0, 867.0]
    assert by_label["Table 2 DrQ"][0][1] == [612.0], "walker's DrQ panel only, up to its 100k"
    assert len(by_label["state SAC"]) == 2, "state SAC on both paper tasks, none on cartpole-balance"
    rad_x, plus_x = by_label["Table 2 RAD"][0][0], by_label["Table 2 RAD+VPCPM"][0][0]
    assert rad_x[0] != plus_x[0] and abs(rad_x[0] - 100_000) < 2_000, "side by side around their step"
    text = md.read_text()
    assert "- Table 2 DrQ: VPCPM paper, Table 2, 5 seeds: encoder learnt end to end" in text, \
        "the curves' references are listed even where the table (50k) has no column for them"


@pytest.mark.parametrize("label, algo", [("RAD frozen vpcpm", "rad"), ("RAD+VPCPM", "rad"), ("drq-finetune", "drq"),
                                         ("DrQ_frozen", "drq"), ("radical", ""), ("scratch", "")])
def test_a_runs_algorithm_is_its_run_json_or_the_start_of_its_label(tmp_path, label, algo):
    from sb3_vpcpm.report import run_algo

    _fake_run(tmp_path / "run", "cartpole-swingup", label, 0, [0.0])
    result = find_runs([tmp_path])[0]
    assert run_algo(result) == algo
    result.meta["algo"] = "DrQ"
    assert run_algo(result) == "drq", "run.json's algo wins"


def test_the_report_lists_each_runs_score_and_wall_time(runs, tmp_path):
    run_json = runs / "vpcpm_s1" / "run.json"
    run_json.write_text(json.dumps({**json.loads(run_json.read_text()), "wall_time_s": 1800.0}))
    table = seed_table(find_runs([runs]), [10_000, 30_000]).splitlines()
    assert table[0] == "| run | task | configuration | seed | 10,000 | 30,000 | wall time |"
    assert len(table) == 2 + 6
    # sorted by task, configuration and seed; a run that stopped at 20k has no score at 30k
    assert table[6] == f"| `{runs / 'vpcpm_s1'}` | cartpole-swingup | RAD frozen vpcpm | 1 | 310.0 | – | 30 min |"
    assert table[2].startswith(f"| `{runs / 'random_s0'}` |") and table[2].endswith("| 150.0 | – | – |")
    md, _ = build_report([runs], tmp_path / "report", at_steps=[10_000])
    assert f"| `{runs / 'vpcpm_s2'}` | cartpole-swingup | RAD frozen vpcpm | 2 | 320.0 | – |" in md.read_text()


def test_a_configuration_keeps_its_colour_in_every_panel(tmp_path, monkeypatch):
    import matplotlib.axes

    from sb3_vpcpm.published import REFERENCES

    lines, bands = [], []
    original_plot, original_fill = matplotlib.axes.Axes.plot, matplotlib.axes.Axes.fill_between

    def plot(ax, *args, **kw):
        drawn = original_plot(ax, *args, **kw)
        lines.append((kw["label"].rsplit(" (", 1)[0], matplotlib.colors.to_hex(drawn[0].get_color())))
        return drawn

    def fill_between(ax, *args, **kw):
        bands.append(kw.get("color"))
        return original_fill(ax, *args, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", plot)
    monkeypatch.setattr(matplotlib.axes.Axes, "fill_between", fill_between)
    # a colour cycle that starts with the published results' colours: the runs' lines must skip them
    from cycler import cycler

    monkeypatch.setitem(matplotlib.rcParams, "axes.prop_cycle",
                        cycler(color=["tab:gray", "tab:olive", "tab:blue", "tab:orange"]))
    # cartpole has the control and the pretrained arm, reacher only the pretrained arm: the arm's colour must not
    # shift to the control's when the control is missing from a panel
    _fake_run(tmp_path / "c_ctrl", "cartpole-swingup", "RAD frozen random (control)", 0, [0, 100])
    _fake_run(tmp_path / "c_vpcpm", "cartpole-swingup", "RAD frozen vpcpm", 0, [0, 200])
    _fake_run(tmp_path / "r_vpcpm", "reacher-easy", "RAD frozen vpcpm", 0, [0, 300])
    build_report([tmp_path], tmp_path / "report", at_steps=[10_000])
    colours = {}
    for label, colour in lines:
        colours.setdefault(label, set()).add(colour)
    assert len(lines) == 3
    assert all(len(c) == 1 for c in colours.values()), f"one colour per configuration across panels: {colours}"
    assert colours["RAD frozen vpcpm"] != colours["RAD frozen random (control)"]
    assert None not in bands, "each band takes its line's colour"
    published = {matplotlib.colors.to_hex(ref.color) for ref in REFERENCES}
    assert not {c for c, in colours.values()} & published, \
        "a run's line never takes a published result's colour"
