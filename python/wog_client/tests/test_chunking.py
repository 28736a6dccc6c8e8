"""Unit tests of wog_client.chunking (numpy only). Run: PYTHONPATH=python python -m unittest discover -s python/wog_client/tests"""

import unittest
from collections import deque

import numpy as np

from wog_client.chunking import AdaptiveEnsembler, ReplanExecutor


class CogACTReference:
    """CogACT's AdaptiveEnsembler.ensemble_action, verbatim in substance (for comparison)."""

    def __init__(self, pred_action_horizon, adaptive_ensemble_alpha=0.0):
        self.action_history = deque(maxlen=pred_action_horizon)
        self.adaptive_ensemble_alpha = adaptive_ensemble_alpha

    def ensemble_action(self, cur_action):
        self.action_history.append(cur_action)
        num_actions = len(self.action_history)
        curr_act_preds = np.stack(
            [pred_actions[i] for (i, pred_actions) in zip(range(num_actions - 1, -1, -1), self.action_history)]
        )
        ref = curr_act_preds[num_actions - 1, :]
        dot_product = np.sum(curr_act_preds * ref, axis=1)
        cos_similarity = dot_product / (np.linalg.norm(curr_act_preds, axis=1) * np.linalg.norm(ref) + 1e-7)
        weights = np.exp(self.adaptive_ensemble_alpha * cos_similarity)
        weights = weights / weights.sum()
        return np.sum(weights[:, None] * curr_act_preds, axis=0)


class ChunkingTest(unittest.TestCase):
    def test_replan_executes_first_8_of_16(self):
        ex = ReplanExecutor(8)
        plans = []

        def plan():
            plans.append(1)
            return np.arange(16, dtype=np.float32)[:, None] + 100 * len(plans)

        seen = [float(ex.step(plan)[0]) for _ in range(24)]
        self.assertEqual(len(plans), 3)
        self.assertEqual(seen, [100.0 * p + t for p in (1, 2, 3) for t in range(8)])
        with self.assertRaises(ValueError):
            ex.set_plan(np.zeros((4, 2)))

    def test_ensemble_matches_cogact_and_rust_vector(self):
        # The same sequence as crates/wog-serve/src/chunking.rs: K = 3, five 4x3 chunks.
        ours, ref = AdaptiveEnsembler(3, 0.1), CogACTReference(3, 0.1)
        for s in range(5):
            c = np.array([[((s * 7 + t * 3 + d) % 5) - 2.0 for d in range(3)] for t in range(4)])
            a, b = ours.ensemble(c), ref.ensemble_action(c)
            np.testing.assert_allclose(a, b, atol=1e-6)
        np.testing.assert_allclose(a, [0.40066544, -0.24013919, -1.05350875], atol=1e-6)

    def test_ensemble_random_against_reference(self):
        rng = np.random.default_rng(0)
        ours, ref = AdaptiveEnsembler(7, 0.1), CogACTReference(7, 0.1)
        for _ in range(20):
            c = rng.normal(size=(16, 7))
            np.testing.assert_allclose(ours.ensemble(c), ref.ensemble_action(c), atol=1e-6)

    def test_ensemble_errors(self):
        with self.assertRaises(ValueError):
            AdaptiveEnsembler(0)
        with self.assertRaises(ValueError):
            AdaptiveEnsembler(3).ensemble(np.zeros((2, 7)))


if __name__ == "__main__":
    unittest.main()
