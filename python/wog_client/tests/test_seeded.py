"""Unit tests of wog_client.policy.SeededPolicy (needs openpi-client for its BasePolicy)."""

import unittest

from wog_client.policy import SeededPolicy


class Recorder:
    def __init__(self):
        self.seen = []
        self.resets = 0

    def infer(self, obs):
        self.seen.append(obs)
        return {"actions": [[0.0]]}

    def reset(self):
        self.resets += 1


class SeededPolicyTest(unittest.TestCase):
    def test_seeds_count_up_and_restart_on_reset(self):
        inner = Recorder()
        p = SeededPolicy(inner, seed=40)
        obs = {"prompt": "push"}
        for _ in range(3):
            p.infer(obs)
        p.reset()
        p.infer(obs)
        self.assertEqual([o["noise_seed"] for o in inner.seen], [40, 41, 42, 40])
        self.assertNotIn("noise_seed", obs, "the caller's dict is not modified")
        self.assertEqual(inner.resets, 1)

    def test_explicit_seed_is_kept_and_negative_seed_refused(self):
        inner = Recorder()
        SeededPolicy(inner, seed=1).infer({"noise_seed": 99})
        self.assertEqual(inner.seen[0]["noise_seed"], 99)
        with self.assertRaises(ValueError):
            SeededPolicy(inner, seed=-1)


if __name__ == "__main__":
    unittest.main()
