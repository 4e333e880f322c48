"""hsdjax.train.report on hand-written run directories with hand-computed numbers."""

import json
import math

import pytest

from hsdjax.train.report import report

E = 2  # evaluation episodes per run: only the lists' shape matters to the report


def write_run(d, method, runs, evals, robot="walker", task="hurdles", score=None, run=None, **top):
    """runs: [(seed, goal_space)]; evals: [(samples, [return_mean per run])]; score: a function
    of the return giving score_mean (default: return / 100); run: config.json's per-run config;
    top: more top-level config.json fields (e.g. skill_digest)."""
    d.mkdir(parents=True)
    cfg = {
        "robot": robot,
        "task": task,
        "method": method,
        "runs": [{"seed": s, "goal_space": g} for s, g in runs],
        **top,
    }
    if run is not None:
        cfg["run"] = run
    (d / "config.json").write_text(json.dumps(cfg))
    lines = []
    for it, (samples, rets) in enumerate(evals):
        scores = [score(r) if score else r / 100 for r in rets]
        lines.append(
            json.dumps(
                {
                    "iteration": it,
                    "samples": samples,
                    "return_mean": rets,
                    "score_mean": scores,
                    "return": [[r] * E for r in rets],
                    "score": [[s] * E for s in scores],
                }
            )
        )
    (d / "evaluations.jsonl").write_text("".join(line + "\n" for line in lines))
    return d


def seeds(*ss):
    return [(s, None) for s in ss]


def summary_of(out):
    return json.loads((out / "summary.json").read_text())


def table_rows(out):
    """{row label: [cells]} of every table row in table.md (sweep rows included)."""
    rows = {}
    for line in (out / "table.md").read_text().splitlines():
        if line.startswith("| ") and not line.startswith("| Method") and "Goal space" not in line:
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def test_mean_and_population_std_over_seeds(tmp_path):
    write_run(
        tmp_path / "runs" / "a",
        "hsd3",
        seeds(0, 1, 2),
        [(1000, [1.0, 2.0, 3.0]), (2000, [2.0, 4.0, 9.0])],
    )
    out = tmp_path / "out"
    res = report([tmp_path / "runs"], out, plot=False)
    assert res["groups"] == 1 and res["curves"] is None and res["table"] == out / "table.md"
    s = summary_of(out)["walker"]["hurdles"]["hsd3"]
    assert s["final_mean"] == pytest.approx(5.0)
    assert s["final_std"] == pytest.approx(math.sqrt(26 / 3))  # ddof=0
    assert s["seeds"] == [0, 1, 2] and s["n"] == 3 and s["samples"] == 2000
    assert s["curve"]["samples"] == [1000, 2000]
    assert s["curve"]["mean"] == pytest.approx([2.0, 5.0])
    assert s["curve"]["std"] == pytest.approx([math.sqrt(2 / 3), math.sqrt(26 / 3)])
    assert table_rows(out)["HSD-3"] == ["**5.00 ± 2.94 (3)**"]
    assert "final = last evaluation" in (out / "table.md").read_text()

    report(tmp_path / "runs" / "a", out, metric="score", plot=False)
    s = summary_of(out)["walker"]["hurdles"]["hsd3"]
    assert s["final_mean"] == pytest.approx(0.05)
    assert s["final_std"] == pytest.approx(math.sqrt(26 / 3) / 100)


def test_pooling_two_directories_on_common_samples(tmp_path):
    write_run(
        tmp_path / "r1",
        "sd",
        seeds(0, 1),
        [(1000, [1.0, 3.0]), (2000, [2.0, 4.0]), (3000, [100.0, 100.0])],
    )
    write_run(tmp_path / "r2", "sd", seeds(2), [(1000, [5.0]), (2000, [9.0]), (2500, [-100.0])])
    out = tmp_path / "out"
    # r1 ran on to 3000 samples: the pooled cell is at 2000, and says so
    with pytest.warns(UserWarning, match="pooled at 2000 samples"):
        res = report([tmp_path / "r1", tmp_path / "r2"], out, plot=False)
    assert res["groups"] == 1
    assert table_rows(out)["SD"] == ["**5.00 ± 2.94 (3)** at 2k"]
    assert "directories that ended at different samples" in (out / "table.md").read_text()
    s = summary_of(out)["walker"]["hurdles"]["sd"]
    assert s["curve"]["samples"] == [1000, 2000] and s["samples"] == 2000
    assert sorted(s["seeds"]) == [0, 1, 2] and s["n"] == 3
    assert s["curve"]["mean"] == pytest.approx([3.0, 5.0])
    assert s["final_std"] == pytest.approx(math.sqrt(26 / 3))  # seeds 2, 4, 9

    write_run(tmp_path / "r3", "sd", seeds(3), [(1500, [1.0])])
    with pytest.raises(ValueError, match="share no evaluation"):
        report(tmp_path, tmp_path / "out2", plot=False)


def test_directories_ending_together_pool_without_a_mark(tmp_path):
    write_run(tmp_path / "r1", "sd", seeds(0), [(1000, [1.0]), (2000, [3.0])])
    write_run(tmp_path / "r2", "sd", seeds(1), [(1000, [5.0]), (2000, [7.0])])
    report(tmp_path, tmp_path / "out", plot=False)
    assert table_rows(tmp_path / "out")["SD"] == ["**5.00 ± 2.00 (2)**"]


def sd_star_sweep(d):
    # goal spaces at 1000 / 2000 samples: a 6 -> 3, b 1 -> 7 (seeds 6, 8), c 2 -> 5
    return write_run(
        d,
        "sd_star",
        [(0, "a"), (1, "a"), (0, "b"), (1, "b"), (0, "c")],
        [(1000, [5.0, 7.0, 1.0, 1.0, 2.0]), (2000, [2.0, 4.0, 6.0, 8.0, 5.0])],
    )


def test_sd_star_picks_best_goal_space_and_lists_sweep(tmp_path):
    sd_star_sweep(tmp_path / "star")
    out = tmp_path / "out"
    assert report(tmp_path / "star", out, plot=False)["groups"] == 1
    summ = summary_of(out)
    s = summ["walker"]["hurdles"]["sd_star"]
    assert s["goal_space"] == "b" and s["seeds"] == [0, 1]
    assert s["final_mean"] == pytest.approx(7.0) and s["final_std"] == pytest.approx(1.0)
    sweep = summ["sd_star_sweep"]["walker"]["hurdles"]
    assert [e["goal_space"] for e in sweep] == ["b", "c", "a"]
    assert [e["final_mean"] for e in sweep] == pytest.approx([7.0, 5.0, 3.0])
    rows = table_rows(out)
    assert rows["SD*"] == ["**7.00 ± 1.00 (2)**"]
    assert rows["b"] == ["**7.00 ± 1.00 (2)**"] and rows["c"] == ["5.00 ± 0.00 (1)"]
    text = (out / "table.md").read_text()
    assert text.index("| b |") < text.index("| c |") < text.index("| a |")

    # after 1000 samples "a" leads
    report(tmp_path / "star", out, at_samples=900, plot=False)
    s = summary_of(out)["walker"]["hurdles"]["sd_star"]
    assert s["goal_space"] == "a" and s["final_mean"] == pytest.approx(6.0)


def test_at_samples_picks_nearest_evaluation(tmp_path):
    write_run(
        tmp_path / "r",
        "sac",
        seeds(0, 1),
        [(1000, [1.0, 1.0]), (2000, [2.0, 4.0]), (3000, [10.0, 20.0])],
    )
    out = tmp_path / "out"
    report(tmp_path, out, at_samples=2400, plot=False)
    s = summary_of(out)["walker"]["hurdles"]["sac"]
    assert s["samples"] == 2000 and s["final_mean"] == pytest.approx(3.0)
    assert s["curve"]["samples"] == [1000, 2000, 3000]  # the curve is still whole
    assert "at ~2.4k samples" in (out / "table.md").read_text()
    report(tmp_path, out, at_samples=2600, plot=False)
    assert summary_of(out)["walker"]["hurdles"]["sac"]["final_mean"] == pytest.approx(15.0)
    # Far past the end of the run: the cell says where its value is from, and the note why.
    report(tmp_path, out, at_samples=5e6, plot=False)
    assert table_rows(out)["SAC"] == ["**15.0 ± 5.0 (2)** at 3k"]
    text = (out / "table.md").read_text()
    assert "more than 10% away" in text and "`--at-samples`" not in text
    report(tmp_path, out, at_samples=3100, plot=False)  # within 10%: nothing to say
    assert table_rows(out)["SAC"] == ["**15.0 ± 5.0 (2)**"]


def test_table_bold_best_dash_missing_and_row_order(tmp_path):
    # the SAC directory sorts first, the table still lists HSD-3 first
    write_run(tmp_path / "a_sac", "sac", seeds(0, 1), [(1000, [10.0, 20.0])])
    write_run(tmp_path / "b_hsd3", "hsd3", seeds(0, 1), [(1000, [2.0, 4.0])])
    write_run(tmp_path / "c_hsd3", "hsd3", seeds(0), [(1000, [0.5])], task="limbo")
    write_run(tmp_path / "d_ant", "sac", seeds(0), [(1000, [1.0])], robot="ant")
    out = tmp_path / "out"
    assert report(tmp_path, out, plot=False)["groups"] == 4
    text = (out / "table.md").read_text()
    walker = text[text.index("## walker") : text.index("## ant")]
    assert "| Method | hurdles | limbo |" in walker
    assert walker.index("| HSD-3 |") < walker.index("| SAC |")
    assert "| HSD-3 | 3.00 ± 1.00 (2) | **0.500 ± 0.000 (1)** |" in walker
    assert "| SAC | **15.0 ± 5.0 (2)** | – |" in walker
    assert "| SAC | **1.00 ± 0.00 (1)** |" in text[text.index("## ant") :]
    assert "ddof=0" in text and "std across seeds" in text


def test_cells_name_their_samples_where_a_task_ended_unevenly(tmp_path):
    # Time budgets stopped HSD-3 at 2k samples and SAC at 300k on hurdles; limbo ended evenly.
    write_run(tmp_path / "h", "hsd3", seeds(0, 1), [(1000, [1.0, 3.0]), (2000, [2.0, 4.0])])
    write_run(tmp_path / "s", "sac", seeds(0, 1), [(2000, [5.0, 5.0]), (300_000, [9.0, 11.0])])
    write_run(tmp_path / "l", "sac", seeds(0), [(1000, [1.0])], task="limbo")
    write_run(tmp_path / "m", "hsd3", seeds(0), [(1000, [2.0])], task="limbo")
    out = tmp_path / "out"
    report(tmp_path, out, plot=False)
    rows = table_rows(out)
    assert rows["HSD-3"] == ["3.00 ± 1.00 (2) at 2k", "**2.00 ± 0.00 (1)**"]
    assert rows["SAC"] == ["**10.0 ± 1.0 (2)** at 300k", "1.00 ± 0.00 (1)"]
    assert "`--at-samples`" in (out / "table.md").read_text()
    # At one sample count the finals are comparable again and the cells say nothing more.
    report(tmp_path, out, plot=False, at_samples=2000)
    assert table_rows(out)["SAC"][0] == "**5.00 ± 0.00 (2)**"
    assert "`--at-samples`" not in (out / "table.md").read_text()


def test_equal_samples_reports_each_task_where_all_its_methods_are(tmp_path):
    # hurdles: HSD-3 stopped at 2k samples, SAC ran to 300k (with an evaluation at 2k, and one at
    # 2.1k that is nearer to nothing asked); limbo: HSD-3 at 1k, SAC at 3k.
    write_run(tmp_path / "h", "hsd3", seeds(0, 1), [(1000, [1.0, 3.0]), (2000, [2.0, 4.0])])
    write_run(tmp_path / "s", "sac", seeds(0, 1),
              [(2000, [5.0, 5.0]), (2100, [6.0, 6.0]), (300_000, [9.0, 11.0])])  # fmt: skip
    write_run(tmp_path / "l", "sac", seeds(0), [(1000, [1.0]), (3000, [7.0])], task="limbo")
    write_run(tmp_path / "m", "hsd3", seeds(0), [(1000, [2.0])], task="limbo")
    out = tmp_path / "out"
    report(tmp_path, out, plot=False, equal_samples=True)
    text = (out / "table.md").read_text()
    assert "| Method | hurdles (at 2k) | limbo (at 1k) |" in text
    assert table_rows(out)["HSD-3"] == ["3.00 ± 1.00 (2)", "**2.00 ± 0.00 (1)**"]
    assert table_rows(out)["SAC"] == ["**5.00 ± 0.00 (2)**", "1.00 ± 0.00 (1)"]
    s = summary_of(out)["walker"]
    assert s["hurdles"]["sac"]["samples"] == 2000 and s["limbo"]["sac"]["samples"] == 1000
    assert "`--at-samples`" not in text and '"at N"' not in text
    # A method without an evaluation near its task's samples says where its cell is from.
    write_run(tmp_path / "g", "sd", seeds(0), [(500, [0.5]), (1800, [0.7])])
    report(tmp_path, out, plot=False, equal_samples=True)
    assert "| Method | hurdles (at 1.8k) | limbo (at 1k) |" in (out / "table.md").read_text()
    assert table_rows(out)["SAC"][0] == "**5.00 ± 0.00 (2)** at 2k"
    assert table_rows(out)["HSD-3"][0] == "3.00 ± 1.00 (2) at 2k"
    assert "none at (or within 10% of) its task's samples" in (out / "table.md").read_text()
    with pytest.raises(ValueError, match="at_samples=2000 and equal_samples=True exclude"):
        report(tmp_path, out, plot=False, at_samples=2000, equal_samples=True)


def test_errors(tmp_path):
    write_run(tmp_path / "ok", "hsd3", seeds(0), [(1000, [1.0])])
    with pytest.raises(ValueError, match=r"'bogus'.*'return'.*'score'"):
        report(tmp_path, tmp_path / "out", metric="bogus")
    with pytest.raises(ValueError, match="no run directories.*empty"):
        (tmp_path / "empty").mkdir()
        report(tmp_path / "empty", tmp_path / "out")

    bad = write_run(tmp_path / "mismatch", "hsd3", seeds(0, 1), [(1000, [1.0, 2.0])])
    rec = json.loads((bad / "evaluations.jsonl").read_text())
    rec["score"] = [[0.0] * E]  # one run's episodes, config.json lists two
    (bad / "evaluations.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(ValueError, match=r"mismatch.evaluations\.jsonl:1.*'score'.*2 runs"):
        report(bad, tmp_path / "out", plot=False)

    # A half-written line inside the file is an error; as the last line (a run killed while
    # writing it) it is skipped with a warning.
    broken = write_run(tmp_path / "broken", "hsd3", seeds(0), [(1000, [1.0]), (2000, [2.0])])
    lines = (broken / "evaluations.jsonl").read_text().splitlines()
    (broken / "evaluations.jsonl").write_text(f'{lines[0]}\n{{"iteration": 1, "samp\n{lines[1]}\n')
    with pytest.raises(ValueError, match=r"broken.evaluations\.jsonl:2: malformed"):
        report(broken, tmp_path / "out", plot=False)
    (broken / "evaluations.jsonl").write_text(f'{lines[0]}\n{{"iteration": 1, "samp')
    with pytest.warns(UserWarning, match=r"evaluations\.jsonl:2: skipping a half-written"):
        report(broken, tmp_path / "out", plot=False)
    assert summary_of(tmp_path / "out")["walker"]["hurdles"]["hsd3"]["samples"] == 1000


def test_empty_evaluations_skipped_with_warning(tmp_path):
    write_run(tmp_path / "ok", "hsd3", seeds(0), [(1000, [1.0])])
    write_run(tmp_path / "fresh", "sac", seeds(0), [])
    with pytest.warns(UserWarning, match="no evaluations"):
        res = report(tmp_path, tmp_path / "out", plot=False)
    assert res["groups"] == 1 and "sac" not in summary_of(tmp_path / "out")["walker"]["hurdles"]
    # A task run stopped before writing evaluations.jsonl is named too; a pre-training run's
    # config.json (no method) is not a task run.
    (tmp_path / "fresh" / "evaluations.jsonl").unlink()
    (tmp_path / "skills").mkdir()
    (tmp_path / "skills" / "config.json").write_text(json.dumps({"robot": "walker"}))
    with pytest.warns(UserWarning) as caught:
        report(tmp_path, tmp_path / "out", plot=False)
    messages = [str(w.message) for w in caught]
    assert any("fresh has no evaluations.jsonl" in m for m in messages), messages
    assert not any("skills" in m for m in messages), messages


def test_a_column_of_mixed_presets_is_flagged(tmp_path):
    write_run(tmp_path / "h", "hsd3", seeds(0), [(1000, [1.0])], run={"preset": "paper"})
    write_run(tmp_path / "s", "sac", seeds(0), [(1000, [2.0])], run={"preset": "smoke"})
    with pytest.warns(UserWarning, match=r"walker/hurdles: runs of different presets"):
        report(tmp_path, tmp_path / "out", plot=False)
    table = (tmp_path / "out" / "table.md").read_text()
    assert (
        "Mixed presets in one column (not comparable): walker/hurdles ['paper', 'smoke']" in table
    )


def test_task_columns_in_the_papers_order(tmp_path):
    for i, task in enumerate(("pole_balance", "stairs", "hurdles")):  # found in this order
        write_run(tmp_path / f"{i}", "sac", seeds(0), [(1000, [1.0])], task=task)
    report(tmp_path, tmp_path / "out", plot=False)
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| Method | hurdles | stairs | pole_balance |" in table


def test_curves_png(tmp_path):
    pytest.importorskip("matplotlib")
    sd_star_sweep(tmp_path / "star")
    write_run(tmp_path / "hsd3", "hsd3", seeds(0, 1), [(1000, [1.0, 2.0]), (2000, [3.0, 5.0])])
    for i, task in enumerate(("limbo", "stairs", "gaps", "goals")):
        write_run(tmp_path / f"sac{i}", "sac", seeds(0), [(10**6, [1.0])], task=task)
    write_run(tmp_path / "ant", "hsd3", seeds(0), [(2 * 10**6, [1.0])], robot="ant")
    res = report(tmp_path, tmp_path / "out")
    data = res["curves"].read_bytes()
    assert res["curves"] == tmp_path / "out" / "curves.png"
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_only_one_experiment_and_each_seed_once_pool(tmp_path):
    base = {"preset": "parallel", "forward_bonus": 0.0, "iterations": 100, "seed": 0}
    evals = [(1000, [1.0, 2.0])]
    write_run(tmp_path / "a" / "plain", "sac", seeds(0, 1), evals, run=base)
    # Longer (iterations) and other seeds: the same experiment, pooled.
    write_run(tmp_path / "a" / "more", "sac", seeds(2, 3), evals, run={**base, "iterations": 500})
    s = report([tmp_path / "a"], tmp_path / "out", plot=False)
    assert s["groups"] == 1 and summary_of(tmp_path / "out")["walker"]["hurdles"]["sac"]["n"] == 4
    # Forward shaping is another experiment: pooling it with the unshaped runs is refused.
    write_run(tmp_path / "b" / "plain", "sac", seeds(0, 1), evals, run=base)
    write_run(tmp_path / "b" / "shaped", "sac", seeds(2, 3), evals,
              run={**base, "forward_bonus": 0.5})  # fmt: skip
    with pytest.raises(ValueError, match=r"walker/hurdles/sac: .*\['forward_bonus'\] differ"):
        report([tmp_path / "b"], tmp_path / "out_b", plot=False)
    # A copied run directory would count its seeds twice.
    write_run(tmp_path / "c" / "run", "sac", seeds(0, 1), evals, run=base)
    write_run(tmp_path / "c" / "copy", "sac", seeds(0, 1), evals, run=base)
    with pytest.raises(ValueError, match="seed 0 is in both"):
        report([tmp_path / "c"], tmp_path / "out_c", plot=False)


def test_sd_default_space_is_the_full_goal_space():
    from hsdjax import goal_spaces as gs
    from hsdjax.train.report import SD_DEFAULT_SPACE

    for robot, space in (("walker", gs.walker_goal_space), ("humanoid", gs.humanoid_goal_space)):
        assert SD_DEFAULT_SPACE[robot] == gs.subset_names(space())[-1]


def test_restricted_goal_spaces_are_rows_of_their_own(tmp_path):
    # SD on x beside the paper's SD (the full goal space), HSD-3 on two goal spaces beside HSD-3
    # on all: four rows, none pooled into another.
    full = "height+x+pitch+left_foot+right_foot"
    write_run(tmp_path / "sd_x", "sd", [(0, "x"), (1, "x")], [(1000, [5.0, 7.0])])
    write_run(tmp_path / "sd_full", "sd", [(2, full)], [(1000, [-1.0])])
    write_run(tmp_path / "hsd3_two", "hsd3", [(0, "x|pitch")], [(1000, [1.0])])
    write_run(tmp_path / "hsd3_all", "hsd3", [(1, None)], [(1000, [3.0])])
    out = tmp_path / "out"
    assert report(tmp_path, out, plot=True)["groups"] == 4
    rows = table_rows(out)
    assert list(rows) == ["HSD-3", "HSD-3 (x, pitch)", "SD", "SD (x)"]
    assert rows["SD"] == ["-1.00 ± 0.00 (1)"] and rows["SD (x)"] == ["**6.00 ± 1.00 (2)**"]
    assert summary_of(out)["walker"]["hurdles"]["sd:x"]["n"] == 2


def test_runs_of_different_skills_do_not_pool(tmp_path):
    evals = [(1000, [1.0])]
    # The same skill at another path (a moved run) pools: the digest is what is compared.
    write_run(tmp_path / "a" / "r0", "hsd3", seeds(0), evals, skill="/x/skill", skill_digest="d1")
    write_run(tmp_path / "a" / "r1", "hsd3", seeds(1), evals, skill="/y/skill", skill_digest="d1")
    assert report(tmp_path / "a", tmp_path / "out_a", plot=False)["groups"] == 1
    write_run(tmp_path / "b" / "r0", "hsd3", seeds(0), evals, skill_digest="d1")
    write_run(tmp_path / "b" / "r1", "hsd3", seeds(1), evals, skill_digest="d2")
    with pytest.raises(ValueError, match=r"walker/hurdles/hsd3: .*\['skill_digest'\] differ"):
        report(tmp_path / "b", tmp_path / "out_b", plot=False)


def test_goal_space_names_match_the_goal_space_module():
    from hsdjax import goal_spaces as gs
    from hsdjax.train.goal_space_choices import subset_names

    for robot, space in (("walker", gs.walker_goal_space), ("humanoid", gs.humanoid_goal_space)):
        assert subset_names(robot) == gs.subset_names(space())
    with pytest.raises(ValueError, match="'ant'.*walker"):
        subset_names("ant")


def test_goal_space_choices_pool_seeds_and_directories(tmp_path):
    a = write_run(tmp_path / "a", "hsd3", seeds(0, 1), [(10, [0, 0]), (20, [0, 0])])
    b = write_run(tmp_path / "b", "hsd3", seeds(2), [(10, [0])])
    write_run(tmp_path / "sac", "sac", seeds(0), [(10, [0])])  # no choices: not in the plot

    def add_choices(run_dir, firsts):
        lines = (run_dir / "evaluations.jsonl").read_text().splitlines()
        recs = [json.loads(line) for line in lines]
        for rec, first in zip(recs, firsts, strict=True):
            rec["first_goal_space"] = first
        (run_dir / "evaluations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))

    # x is index 1, height+x index 5; at 10 samples 6 episodes: x 3, height 1, height+x 2
    add_choices(a, [[[1, 1], [0, 5]], [[1, 1], [1, 1]]])
    add_choices(b, [[[1, 5]]])
    out = report([tmp_path], tmp_path / "out")
    choices = json.loads(out["choices"].read_text())
    assert list(choices) == ["walker"] and list(choices["walker"]["hurdles"]) == ["hsd3"]
    c = choices["walker"]["hurdles"]["hsd3"]
    assert c["samples"] == [10, 20] and c["spaces"][1] == "x" and c["spaces"][5] == "height+x"
    assert c["fraction"][0][:6] == pytest.approx([1 / 6, 0.5, 0, 0, 0, 1 / 3], abs=1e-4)
    assert c["fraction"][1][1] == 1.0 and sum(c["fraction"][1]) == 1.0
    assert (tmp_path / "out" / "goal_space_choices.png").stat().st_size > 0


def test_goal_space_choices_absent_without_skill_methods(tmp_path):
    write_run(tmp_path / "sac", "sac", seeds(0), [(10, [0])])
    assert report([tmp_path], tmp_path / "out")["choices"] is None
    assert not (tmp_path / "out" / "goal_space_choices.json").exists()


def test_by_skill_makes_a_row_per_skill_named_by_its_directory(tmp_path):
    evals = [(1000, [1.0])]
    write_run(tmp_path / "r0", "sd", seeds(0), evals, skill="/x/single/skill", skill_digest="d1")
    write_run(tmp_path / "r1", "sd", seeds(1), evals, skill="/x/multi", skill_digest="d2")
    write_run(tmp_path / "r2", "sd", seeds(2), [(1000, [3.0])], skill="/y/multi/skill",
              skill_digest="d2")  # fmt: skip
    with pytest.raises(ValueError, match="--by-skill"):
        report(tmp_path, tmp_path / "out", plot=False)
    out = tmp_path / "out_by_skill"
    assert report(tmp_path, out, plot=False, by_skill=True)["groups"] == 2
    rows = table_rows(out)
    assert rows["SD [single]"][0].startswith("1.00 ± 0.00 (1)")
    assert rows["SD [multi]"][0] == "**2.00 ± 1.00 (2)**"  # the best of the column
    summary = summary_of(out)["walker"]["hurdles"]
    assert set(summary) == {"sd@single", "sd@multi"}


def test_unique_states_pool_directories_weighted_by_their_runs(tmp_path):
    a = write_run(tmp_path / "a", "hsd3", seeds(0, 1), [(10, [0, 0])])
    b = write_run(tmp_path / "b", "hsd3", seeds(2), [(10, [0])])
    c = write_run(tmp_path / "c", "sac", seeds(0), [(10, [0])])
    logs = {a: [(10, 4.0), (20, 10.0)], b: [(10, 1.0), (20, 7.0), (30, 9.0)], c: [(20, 3.0)]}
    for run_dir, points in logs.items():
        lines = [json.dumps({"samples": s, "train/unique_states": u}) for s, u in points]
        (run_dir / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    out = report([tmp_path], tmp_path / "out")
    curves = json.loads(out["unique_states"].read_text())["walker"]["hurdles"]
    # a holds 2 runs, b 1: on their common samples 10 and 20, (2 * 4 + 1) / 3 and (2 * 10 + 7) / 3
    assert curves["hsd3"] == {"samples": [10, 20], "mean": [3.0, 9.0]}
    assert curves["sac"] == {"samples": [20], "mean": [3.0]}
    assert (tmp_path / "out" / "unique_states.png").stat().st_size > 0
    assert report([c], tmp_path / "out_c", plot=False)["unique_states"] is not None
    (c / "metrics.jsonl").write_text(json.dumps({"samples": 5, "train/falls": 1}) + "\n")
    assert report([c], tmp_path / "out_none", plot=False)["unique_states"] is None
