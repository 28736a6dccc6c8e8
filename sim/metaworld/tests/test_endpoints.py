import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import endpoints  # noqa: E402


def test_split_error_separates_depth_from_the_image_plane():
    cam = np.array([1.0, 0.0, 1.0])
    goal = np.array([0.0, 0.8, 0.2])
    ray = (goal - cam) / np.linalg.norm(goal - cam)
    across_dir = np.cross(ray, [0.0, 0.0, 1.0])
    across_dir /= np.linalg.norm(across_dir)
    point = goal + 0.03 * ray + 0.04 * across_dir
    across, along = endpoints.split_error(point, goal, cam)
    assert abs(across - 0.04) < 1e-9 and abs(along - 0.03) < 1e-9
    # Behind the goal counts the same as in front of it.
    assert abs(endpoints.split_error(goal - 0.03 * ray, goal, cam)[1] - 0.03) < 1e-9


def test_table_reads_eval_results_and_refuses_old_ones(tmp_path, capsys):
    start = [0.0, 0.6, 0.02]
    ends = [{"closest": 0.02, "hand": [0.0, 0.8, 0.2], "object": start, "goal": [0.0, 0.8, 0.2], "object_start": start},
            {"closest": 0.12, "hand": [0.1, 0.7, 0.2], "object": start, "goal": [0.0, 0.8, 0.2], "object_start": start}]
    push = [{"closest": 0.2, "hand": [0.0, 0.8, 0.05], "object": [0.0, 0.65, 0.02], "goal": [0.0, 0.85, 0.02],
             "object_start": start}]
    res = {"conditions": {"none": {"tasks": {"reach-v3": {"per_episode": [True, False], "per_episode_end": ends},
                                             "push-v3": {"per_episode": [False], "per_episode_end": push}}}}}
    p = tmp_path / "results.json"
    p.write_text(json.dumps(res))
    assert endpoints.main([str(p)]) == 0
    out = capsys.readouterr().out
    row = [line for line in out.splitlines() if line.startswith("| reach-v3")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "1/2" and cells[2] == "7.0"  # the median of 2 and 12 cm
    # the failed episode is 14.1 cm from the goal in all: split into across + along whose squares add up to it
    a, b = float(cells[3]), float(cells[4])
    assert abs(np.hypot(a, b) - 100 * np.hypot(0.1, 0.1)) < 0.1
    # push: the puck moved 5 cm and the hand ended 15.3 cm from it
    row = [line for line in out.splitlines() if line.startswith("| push-v3")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5] == "5.0" and cells[6] == "15.3", cells
    del res["conditions"]["none"]["tasks"]["reach-v3"]["per_episode_end"]
    p.write_text(json.dumps(res))
    assert endpoints.main([str(p)]) == 2
