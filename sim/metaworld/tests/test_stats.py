"""The bootstrap intervals of sim/metaworld/stats.py: a paired difference of identical runs is exactly 0, of
all-success vs all-failure exactly 100 points; intervals contain the point and shrink with more episodes; the
paired markdown table of the results analyses."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import stats  # noqa: E402


def coin(rng, tasks, eps, p):
    return (rng.random((tasks, eps)) < p).astype(float)


def test_paired_difference_of_identical_runs_is_zero_and_of_opposites_is_100():
    rng = np.random.default_rng(0)
    a = [coin(rng, 3, 10, 0.5) for _ in range(3)]
    assert stats.paired_difference(a, a) == (0.0, 0.0, 0.0)
    ones = [np.ones((3, 10)) for _ in range(3)]
    zeros = [np.zeros((3, 10)) for _ in range(3)]
    assert stats.paired_difference(ones, zeros) == (100.0, 100.0, 100.0)


def test_suite_interval_contains_the_mean_and_narrows_with_episodes():
    rng = np.random.default_rng(1)
    small = [coin(rng, 10, 4, 0.6) for _ in range(3)]
    big = [coin(rng, 10, 40, 0.6) for _ in range(3)]
    m, lo, hi = stats.suite_interval(small)
    assert lo <= m <= hi
    mb, lob, hib = stats.suite_interval(big)
    assert lob <= mb <= hib
    assert hib - lob < hi - lo
    assert 50 < mb < 70


def test_outcomes_reads_eval_results_per_task():
    res = {"conditions": {"none": {"tasks": {"a": {"per_episode": [True, False]}, "b": {"per_episode": [True, True, False]}}}}}
    x = stats.outcomes(res, "none", ["a", "b"])
    assert x.tolist() == [[1.0, 0.0], [1.0, 1.0]]
    assert stats.outcomes(res, "camera", ["a"]) is None


def test_paired_table_rows_count_successes_and_differ_from_the_first(tmp_path, capsys):
    def results(per_episode):
        return {"conditions": {"none": {"tasks": {"reach-v3": {"per_episode": per_episode}}}}}

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(results([True, False, False, False])))
    b.write_text(json.dumps(results([True, True, True, False])))
    stats.paired_table([("base", a), ("other", b), ("missing", tmp_path / "none.json")], "run", "base", ["reach-v3"])
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4, lines  # header, rule, two rows: the missing file is skipped
    assert lines[2].startswith("| base | 1/4, 25 % [") and lines[2].endswith("|  |")
    assert lines[3].startswith("| other | 3/4, 75 % [") and "| +50.0 [" in lines[3]


def test_cli_pairs_policies_over_their_training_seeds(tmp_path, monkeypatch, capsys):
    def results(path, per_episode):
        path.write_text(json.dumps({"conditions": {"none": {"tasks": {"reach-v3": {"per_episode": per_episode}}}}}))
        return str(path)

    a = ",".join([results(tmp_path / "a0.json", [True, False, False, False]),
                  results(tmp_path / "a1.json", [True, True, False, False])])
    b = ",".join([results(tmp_path / "b0.json", [True, True, True, True]),
                  results(tmp_path / "b1.json", [True, True, True, True])])
    monkeypatch.setattr(sys, "argv", ["stats.py", a, b])
    stats.main()
    rows = capsys.readouterr().out.splitlines()[2:]
    assert len(rows) == 2, rows
    assert rows[0].split()[1:4] == ["2", "8", "37.5"], rows[0]  # two seeds, 8 episodes, 3 of 8
    assert rows[1].split()[1:4] == ["2", "8", "100.0"], rows[1]
    assert "+62.5 [" in rows[1]  # b − a over both seeds, paired
    monkeypatch.setattr(sys, "argv", ["stats.py", a, b.split(",")[0]])
    with pytest.raises(ValueError, match="same seeds"):
        stats.main()
