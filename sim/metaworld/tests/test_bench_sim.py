"""bench_sim's tables: mean ± sample sd over seeds per task and on average, and the held-out loss table."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_sim  # noqa: E402
import summary_tables  # noqa: E402


def result(rates: dict[str, float]) -> dict:
    """Two episodes per task: rate 0.5 is one success then one failure."""
    per = {0.0: [False, False], 0.5: [True, False], 1.0: [True, True]}
    return {"conditions": {"none": {"tasks": {t: {"rate": r, "per_episode": per[r]} for t, r in rates.items()}}}}


def test_success_table_reports_mean_and_sample_sd_over_seeds():
    tasks = ["reach-v3", "push-v3"]
    summary = {
        "seeds": [0, 1, 2],
        "eval_episodes": 2,
        "train_seconds": {"vanilla": [60.0, 120.0, 180.0], "wog": [], "no-cotrain": []},
        "results": {
            "expert": [result({"reach-v3": 1.0, "push-v3": 1.0})],
            "vanilla": [result({"reach-v3": 0.0, "push-v3": 0.5}), result({"reach-v3": 0.5, "push-v3": 0.5}),
                        result({"reach-v3": 1.0, "push-v3": 0.5})],
        },
    }
    md = summary_tables.tables(summary, tasks, ["none"])
    rows = {}
    for line in md.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split("|")[1].strip(), line)  # the per-task table comes first
    # reach: 0, 50, 100 -> mean 50, sample sd 50; push: 50 x3 -> 50 ± 0; averages 25, 50, 75 -> 50 ± 25.
    assert "| vanilla | 50 ± 50 | 50 ± 0 | **50.0 ± 25.0** |" == rows["vanilla"]
    assert "| expert | 100 | 100 | **100.0** |" == rows["expert"]
    assert "wog" not in rows
    assert "vanilla 2.0" in md  # minutes of training, mean over seeds
    # The suite averages with bootstrap intervals: the expert is 100 with no spread; vanilla 50 inside its interval.
    assert "| expert | 100.0 [100.0, 100.0] (n=4) |" in md
    van = next(line for line in md.splitlines() if line.startswith("| vanilla | 50.0 ["))
    lo, hi = (float(x) for x in van.split("[")[1].split("]")[0].split(","))
    assert lo < 50 < hi


def test_offline_table_lists_each_checkpoint_with_its_spread():
    rows = {
        "wog": [{"flow_from_z": 0.3, "flow_with_future": 0.5, "condition_cos_mean": 0.8,
                 "condition_cos_per_query": [0.7, 0.9], "condition_cos_of_mean": 0.5},
                {"flow_from_z": 0.5, "flow_with_future": 0.7, "condition_cos_mean": 0.6,
                 "condition_cos_per_query": [0.5, 0.65], "condition_cos_of_mean": 0.7}],
        "vanilla": [{"flow_from_z": 0.25, "flow_with_future": None, "condition_cos_mean": None,
                     "condition_cos_per_query": None}],
    }
    md = summary_tables.offline_table(rows, Path("/data/eval"))
    lines = [line for line in md.splitlines() if line.startswith("| ")]
    assert lines[1] == "| wog | 0.4000 ± 0.1414 | 0.6000 ± 0.1414 | 0.7000 ± 0.1414 | 0.500 / 0.900 | 0.6000 ± 0.1414 |"
    assert lines[2] == "| vanilla | 0.2500 | - | - | - | - |"


def test_progress_lines_read_the_running_jobs_files(tmp_path):
    run = tmp_path / "vanilla"
    assert bench_sim.train_progress(run, 3000) == "starting"
    run.mkdir()
    rows = [{"step": 10 * i, "flow": 1.0 / i, "samples_per_s": 200.0, "step_s": 0.16} for i in range(1, 31)]
    rows.insert(5, {"step": 55, "eval": {"flow_from_z": 0.3}})
    (run / "metrics.jsonl").write_text("".join(bench_sim.json.dumps(r) + "\n" for r in rows))
    line = bench_sim.train_progress(run, 3000)
    # 2700 steps left at 0.16 s each: 7.2 minutes.
    assert line == "step 300/3000, 200 samples/s, flow 0.033, ETA 7.2 min", line
    ev = tmp_path / "ck" / "eval"
    ev.parent.mkdir()
    assert bench_sim.eval_progress(ev) == "starting"
    (ev.parent / "eval.eval.log").write_text("connected to ws://...\n[none] reach-v3                   3/10  (12.0 s)\n")
    assert bench_sim.eval_progress(ev).startswith("[none] reach-v3") and "3/10" in bench_sim.eval_progress(ev)


def test_run_jobs_reports_progress_while_jobs_run(capsys, monkeypatch):
    import time as _time
    monkeypatch.delenv("WOG_NO_PROGRESS", raising=False)
    got = bench_sim.run_jobs({"a": ([], lambda: (_time.sleep(0.35), 1)[1]), "b": (["a"], lambda: 2)}, 1,
                             {"a": lambda: "step 5/10"}, every=0.1)
    assert got == {"a": 1, "b": 2}
    out = capsys.readouterr().out
    assert "a: step 5/10  (0/2 done)" in out, out


def test_low_label_tables_report_its_own_variants_and_differences():
    import bench_lowlabel

    tasks = ["reach-v3", "push-v3"]
    summary = {
        "seeds": [0], "eval_episodes": 2, "train_seconds": {"vanilla": [60.0], "wog-videos": [120.0]},
        "results": {"expert": [result({"reach-v3": 1.0, "push-v3": 1.0})],
                    "vanilla": [result({"reach-v3": 0.0, "push-v3": 0.5})],
                    "wog-videos": [result({"reach-v3": 1.0, "push-v3": 0.5})]},
    }
    pairs = tuple(p for p in bench_lowlabel.PAIRS if set(p) <= {"vanilla", "wog-videos"})
    md = summary_tables.tables(summary, tasks, ["none"], ("vanilla", "wog-videos"), pairs)
    assert "| wog-videos | 100 | 50 | **75.0** |" in md
    # Episode for episode, WoG + videos solves reach where vanilla fails: +50 points on the suite.
    assert "| wog-videos − vanilla | +50.0 [" in md
    assert "no-cotrain" not in md


def test_low_label_mixture_masks_the_videos_actions(tmp_path):
    import tomllib

    import bench_lowlabel

    p = bench_lowlabel.mixture(tmp_path / "m.toml", "mix", [("demos", tmp_path / "a", 0.5, True),
                                                          ("videos", tmp_path / "b", 0.5, False)])
    m = tomllib.loads(p.read_text())
    assert m["mode"] == "weights"
    assert [(d["name"], d.get("has_actions", True)) for d in m["datasets"]] == [("demos", True), ("videos", False)]


def test_stage_steps_split_the_variant_budget_between_the_stages():
    assert bench_sim.stage_steps(4500, None) == (1500, 3000)
    assert bench_sim.stage_steps(4500, 1500) == (1500, 3000)  # the main job's split
    assert sum(bench_sim.stage_steps(3001, None)) == 3001
    for bad in (0, 4500, 5000):
        with pytest.raises(SystemExit, match="--stage1-steps"):
            bench_sim.stage_steps(4500, bad)


def test_records_of_a_finished_seed_are_saved_alone_and_restored(tmp_path):
    """--records: a seed whose evaluations finished is saved without the seed still training; a later run restores
    it (its runs count as trained and evaluated) and never overwrites what it already has."""
    out, rec = tmp_path / "run", tmp_path / "records"
    for seed in (0, 1):
        (out / f"seed{seed}" / "vanilla" / "eval").mkdir(parents=True)
        (out / f"seed{seed}" / "vanilla" / "bench_train.json").write_text('{"seconds": 60.0}')
    (out / "seed0" / "vanilla" / "eval" / "results.json").write_text('{"conditions": {}}')
    bench_sim.save_records(out, rec, [0])
    assert (rec / "seed0" / "vanilla" / "results.json").exists()
    assert (rec / "seed0" / "vanilla" / "bench_train.json").exists()
    assert not (rec / "seed1").exists()
    fresh = tmp_path / "fresh"
    bench_sim.restore_records(rec, fresh)
    assert (fresh / "seed0" / "vanilla" / "eval" / "results.json").read_text() == '{"conditions": {}}'
    assert bench_sim.train("wog", "vanilla", fresh / "seed0" / "vanilla", 10, 0, fresh, []) == 60.0
    (fresh / "seed0" / "vanilla" / "bench_train.json").write_text('{"seconds": 1.0}')
    bench_sim.restore_records(rec, fresh)
    assert (fresh / "seed0" / "vanilla" / "bench_train.json").read_text() == '{"seconds": 1.0}'


def test_interval_tables_give_each_task_its_interval():
    tasks = ["reach-v3", "push-v3"]
    summary = {"seeds": [0], "results": {"expert": [result({"reach-v3": 1.0, "push-v3": 1.0})],
                                         "vanilla": [result({"reach-v3": 0.5, "push-v3": 0.0})]}}
    md = "\n".join(summary_tables.interval_tables(summary, tasks, ["none"], ("vanilla",), ()))
    assert "| policy | reach | push |" in md
    # Two episodes of reach, one success: 50 % and a bootstrap interval that spans both outcomes.
    assert "| vanilla | 50 [0, 100] | 0 [0, 0] |" in md
    assert "| expert | 100 [100, 100] | 100 [100, 100] |" in md
