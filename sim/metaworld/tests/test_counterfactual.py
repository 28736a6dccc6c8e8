import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import counterfactual  # noqa: E402
import simlib  # noqa: E402


def test_recombined_layout_puts_one_layouts_object_beside_anothers_goal():
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    a = simlib.layouts("reach-v3", 1)[0]
    b = simlib.layouts("reach-v3", 0)[3]
    va, vb = simlib.layout_vec(a), simlib.layout_vec(b)
    assert np.linalg.norm(va[:3] - vb[:3]) > 0.01 and np.linalg.norm(va[3:] - vb[3:]) > 0.01
    env = simlib.make_env("reach-v3")
    env.set_task(simlib.recombined(a, va[:3], vb[3:]))
    obs, _ = env.reset()
    np.testing.assert_allclose(obs[4:7], va[:3], atol=1e-3)  # the object of layout a
    np.testing.assert_allclose(obs[36:39], vb[3:], atol=1e-6)  # the goal of layout b
    env.set_task(simlib.recombined(a, vb[:3], va[3:]))
    obs, _ = env.reset()
    np.testing.assert_allclose(obs[4:7], vb[:3], atol=1e-3)
    np.testing.assert_allclose(obs[36:39], va[3:], atol=1e-6)
    env.close()


def test_tracked_point_is_the_hand_for_reach_and_the_object_otherwise():
    obs = np.arange(39, dtype=float)
    np.testing.assert_array_equal(counterfactual.tracked_point("reach-v3", obs), [0, 1, 2])
    np.testing.assert_array_equal(counterfactual.tracked_point("push-v3", obs), [4, 5, 6])


def test_partner_skips_training_layouts_a_swap_would_make_impossible():
    # reach's reset_model redraws until object and goal are 0.15 m apart in xy; on a frozen layout it would loop.
    vi = np.array([0.0, 0.6, 0.02, 0.0, 0.85, 0.2])
    close = np.array([0.0, 0.75, 0.02, 0.05, 0.9, 0.2])  # its object 0.10 m from vi's goal
    far = np.array([0.1, 0.6, 0.02, -0.1, 0.85, 0.2])
    assert not counterfactual.compatible(vi, close) and counterfactual.compatible(vi, far)
    assert counterfactual.partner(vi, [close, far], 0) == 1
    for i, lay in enumerate(simlib.layouts("reach-v3", 1)[:40]):
        j = counterfactual.partner(simlib.layout_vec(lay), [simlib.layout_vec(t) for t in simlib.layouts("reach-v3", 0)[:20]], i % 20)
        assert 0 <= j < 20


def test_first_frames_are_each_of_the_tasks_episodes_stored_first_frame_and_chunk(tmp_path):
    """In a dataset of two tasks, the second task's episodes: their stored first frames are the renders of that
    task's training layouts, and their chunks the expert's there (a one-task reader took the first task's)."""
    import gen_demos

    out = tmp_path / "ll"
    assert gen_demos.main(["--tasks", "reach-v3,push-v3", "--episodes", "2", "--pix-fmt", "yuv444p", "--crf", "0",
                           "--no-progress", "--out", str(out)]) == 0
    got = counterfactual.first_frames(out, "push-v3", 2)
    assert [layout for _, _, layout in got] == [(0, 0), (0, 1)]
    env = simlib.EpisodeEnv("push-v3")
    expert = simlib.expert_policy("push-v3")
    for (frame, actions, _), lay in zip(got, simlib.layouts("push-v3", 0)[:2]):
        img, obs = env.reset(lay)
        # lossless: the frame is the render, but for push's green goal dot, which a fresh reset draws about a
        # pixel away from where the recording had it (a handful of pixels; reach's frames differ in hundreds)
        assert (np.abs(frame.astype(int) - img.astype(int)).max(axis=2) > 20).sum() <= 12
        assert actions.shape == (16, 4)
        np.testing.assert_allclose(actions[0], np.clip(expert.get_action(obs), -1, 1), atol=1e-6)
    env.close()
