"""The results table's figures from a run's rows, and its Markdown and PNGs."""

from types import SimpleNamespace

from benchmarks.table import human_effort, job_config, stable_step
from benchmarks.table_report import write_report


def test_stable_90_is_the_first_90_that_no_later_evaluation_falls_below_80_from():
    ev = [{"step": s, "success_rate": r} for s, r in
          ((0, 0.5), (10, 0.95), (20, 0.7), (30, 0.9), (40, 0.85), (50, 1.0))]  # fmt: skip
    assert stable_step(ev) == 30  # 10 reached 90% but 20 fell to 70%
    assert stable_step(ev[:3]) is None


def test_the_humans_share_in_the_first_and_last_tenth_and_its_total():
    rows = [{"kind": "episode", "step": s, "length": 10, "interventions": h}
            for s, h in ((10, 8), (100, 2), (950, 1), (1000, 0))]  # fmt: skip
    got = human_effort(rows, steps=1000)
    assert got == {"human_steps": 11, "human_share_first": 0.5, "human_share_last": 0.05}


def test_the_job_configs_of_a_row_and_the_report(tmp_path):
    args = SimpleNamespace(steps=None, eval_every=None, episodes=20, bc_steps=500)
    sac = job_config("stack", "sac+human", 2, ["ds-1"], args)
    assert sac["steps"] == 100_000 and sac["interventions"] == "scripted" and sac["seed"] == 2
    assert job_config("lift", "bc", 0, ["d"], args)["learner"] == {"algo": "bc"}
    runs = [
        {"task": "lift", "method": m, "seed": s, "step0": 0.6, "stable_90": 5000,
         "final": {"success_rate": 0.9 + 0.01 * s, "cycle_time_s": 1.5}, "wall_s": 600,
         "curve": [(0, 0.6), (5000, 0.95)], "human_share_first": 0.5, "human_share_last": 0.1,
         "human_steps": 300}
        for m in ("bc", "sac", "sac+human") for s in (0, 1, 2)
    ]  # fmt: skip
    md = write_report(runs, {"lift": {"job": "j", "ok": True, "summary": "3 episodes"}}, args,
                      img_dir=tmp_path)  # fmt: skip
    assert "| SAC + demos + interventions | **91%** (90%, 91%, 92%)" in md
    assert "50% -> 10%, 300 steps" in md and "passed" in md
    assert (tmp_path / "results_lift.png").read_bytes()[:4] == b"\x89PNG"


def test_a_variant_merges_its_learner_section_and_reports_as_a_row_of_its_own(tmp_path):
    args = SimpleNamespace(steps=None, eval_every=None, episodes=20, bc_steps=500,
                           learner={"gripper_critic": True}, variant="grasp")  # fmt: skip
    assert job_config("stack", "sac", 0, ["d"], args)["learner"] == {"gripper_critic": True}
    assert job_config("stack", "bc", 0, ["d"], args)["learner"] == {"algo": "bc"}
    base = {"task": "stack", "seed": 0, "step0": 0.4, "stable_90": None, "wall_s": 60,
            "curve": [(0, 0.4)], "final": {"success_rate": 0.5, "cycle_time_s": 3.0}}  # fmt: skip
    runs = [base | {"method": "sac"},
            base | {"method": "sac", "variant": "grasp", "learner": {"gripper_critic": True},
                    "final": {"success_rate": 0.7, "cycle_time_s": 3.0}}]  # fmt: skip
    md = write_report(runs, {}, args, img_dir=tmp_path)
    lines = [x for x in md.splitlines() if x.startswith("| SAC")]
    assert lines[0].startswith("| SAC + demos | **50%**")
    assert lines[1].startswith('| SAC + demos [grasp: `{"gripper_critic": true}`] | **70%**')


def test_the_report_reads_every_finished_run_in_order(tmp_path):
    import json

    from benchmarks.table import finished_runs

    for name, task, method, variant, seed in [
        ("stack_sac@a_s0", "stack", "sac", "a", 0), ("lift_sac_s1", "lift", "sac", None, 1),
        ("lift_bc_s0", "lift", "bc", None, 0), ("lift_sac_s0", "lift", "sac", None, 0),
    ]:  # fmt: skip
        d = tmp_path / "runs" / name
        d.mkdir(parents=True)
        (d / "result.json").write_text(json.dumps(
            {"task": task, "method": method, "variant": variant, "seed": seed}))  # fmt: skip
    (tmp_path / "runs" / "lift_sac_s2").mkdir()  # unfinished: no result yet
    got = [(r["task"], r["method"], r["seed"]) for r in finished_runs(tmp_path)]
    assert got == [("lift", "bc", 0), ("lift", "sac", 0), ("lift", "sac", 1), ("stack", "sac", 0)]


def test_a_fresh_clone_reads_the_record_and_a_run_dir_wins_over_it(tmp_path):
    import json

    from benchmarks.table import _verified, finished_runs

    record, out = tmp_path / "record", tmp_path / "out"
    record.mkdir()
    for name, seed, final in [("lift_sac_s0", 0, 0.5), ("lift_sac_s1", 1, 0.6)]:
        (record / f"{name}.json").write_text(json.dumps(
            {"task": "lift", "method": "sac", "seed": seed, "final": final}))  # fmt: skip
    (record / "verified.json").write_text(json.dumps({"lift": {"job": "a", "ok": True}}))
    assert [r["final"] for r in finished_runs(out, record)] == [0.5, 0.6]  # no OUT at all
    assert _verified(out, record) == {"lift": {"job": "a", "ok": True}}
    d = out / "runs" / "lift_sac_s1"
    d.mkdir(parents=True)
    (d / "result.json").write_text(json.dumps(
        {"task": "lift", "method": "sac", "seed": 1, "final": 0.9}))  # fmt: skip
    assert [r["final"] for r in finished_runs(out, record)] == [0.5, 0.9]
