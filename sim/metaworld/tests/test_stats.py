"""The bootstrap intervals of sim/metaworld/stats.py: a paired difference of identical runs is exactly 0, of
all-success vs all-failure exactly 100 points; intervals contain the point and shrink with more episodes."""

import sys
from pathlib import Path

import numpy as np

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
