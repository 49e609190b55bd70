import csv
import json

import numpy as np
import pytest

from sb3_vpcpm.callbacks import EVAL_FIELDS, read_eval_csv
from sb3_vpcpm.report import build_report, curves, find_runs, score_at, summary_table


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
    with pytest.raises(FileNotFoundError, match=r"No eval\.csv"):
        find_runs([tmp_path])


def test_one_seed_shows_the_std_over_its_episodes(tmp_path):
    _fake_run(tmp_path / "one", "cartpole-swingup", "RAD finetune scratch", 0, [100.0, 210.0])
    table = summary_table(find_runs([tmp_path]), [10_000])
    # returns 209 and 211: std over the two episodes is 1, not the "± 0" of a single seed
    assert "210 ± 1 (1 seed, 2 episodes)" in table
