"""The Table 1 writer's protocol rules, on synthetic result records (no training)."""
from __future__ import annotations

import json
import re

import pytest

from agents.campaign.cells import budget, cell_comparison
from agents.campaign.protocol import critic_divergence, disagrees, read_findings, read_notes, still_rising
from agents.campaign.render import markdown, write_table
from agents.campaign.results import ResultError, load_results, stem_of


def result(seed: int, curve: list[float], wall: float = 3600.0, resumed: int | None = None,
           algorithm: str = "recoil", dataset: str = "hopper-random+expert") -> dict:
    evaluations = [{"step": 10_000 * (k + 1), "normalized_score": score, "d4rl_normalized_score": score}
                   for k, score in enumerate(curve)]
    return {"algorithm": algorithm, "dataset": dataset, "seed": seed, "steps": 10_000 * len(curve),
            "precision": "bf16", "compile": True, "eval_every": 10_000, "eval_episodes": 10,
            "final_episodes": 50, "evaluations": evaluations, "last_evaluation": evaluations[-1],
            "final_evaluation": evaluations[-1], "wall_time_s": wall, "resumed_from_step": resumed,
            "reference_scores": {"ours": [20.0, 2020.0], "d4rl": [-20.0, 3980.0]}}


def test_a_cell_rising_by_more_than_the_seeds_std_is_extended():
    rising = [result(s, [10, 20, 30 + s]) for s in range(3)]  # +10.0 against a std of 0.8
    assert still_rising(rising)


@pytest.mark.parametrize("last", [[30, 10, 20], [20, 20, 20.5]])
def test_a_flat_or_noisy_cell_is_not_extended(last):
    # mean up 0 against std 8.2; mean up 0.17 against std 0.24
    group = [result(s, [5, 20, score]) for s, score in enumerate(last)]
    assert not still_rising(group)


def test_a_rising_reference_row_is_not_extended():
    # the protocol runs the reference rows (bc, ivlearn) at one length
    runs = [result(s, [10, 20, 30 + s], algorithm=a) for s in range(3) for a in ("recoil", "ivlearn")]
    extensions = markdown(runs, 30_000, datasets=["hopper-random+expert"]).split("## Extensions")[1].split("##")[0]
    assert "- hopper-random+expert, recoil (bf16, compiled)" in extensions
    assert "ivlearn" not in extensions.split("one length):")[1]


def test_budget_times_only_runs_that_did_not_resume():
    runs = [result(0, [1, 2], wall=1800), result(1, [1, 2], wall=3600), result(2, [1, 2], wall=60, resumed=10_000)]
    assert budget(runs, 20_000) == [("recoil (bf16, compiled)", 2, pytest.approx(0.75), 1800, 3600, 36)]
    md = markdown(runs, 20_000, datasets=["hopper-random+expert"])
    assert "| recoil (bf16, compiled) | 2 | 0.75 | 1800, 3600 | 27 (36 runs) |" in md.split("## Budget")[1]


def test_runs_that_read_the_expert_split_only_stand_for_their_task_s_other_datasets():
    """ivlearn's runs on hopper-random+expert fill hopper's other rows, marked, and count once;
    recoil's, which read the offline mixture, fill only their own."""
    runs = [result(s, [10, 20 + s], algorithm=a, wall=3600) for s in range(3) for a in ("ivlearn", "recoil")]
    runs += [result(s, [1, 2], algorithm="ivlearn", dataset="walker2d-medium+expert") for s in range(3)]
    md = markdown(runs, 20_000)
    final = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in
             md.split("## Final score")[1].split("## Every")[0].splitlines() if line.startswith("| hopper")
             or line.startswith("| walker2d") or line.startswith("| ant")}
    for dataset in ("hopper-medium+expert", "hopper-random+few-expert"):
        assert final[dataset][-1].startswith("21.0 ± 0.8 (n=3, runs of hopper-random+expert)")
        assert final[dataset][-2].startswith("missing")  # recoil
    assert final["walker2d-random+expert"][-1].startswith("2.0 ± 0.0 (n=3, runs of walker2d-medium+expert)")
    assert final["ant-random+expert"][-1].startswith("missing")
    assert md.count("| ivlearn (bf16, compiled) | 3, runs of ") == 4
    assert "9 runs." in md
    budget_rows = md.split("## Budget")[1]
    assert "| ivlearn (bf16, compiled) | 6 | 1.00 | 3600, 3600 | 12 (12 runs) |" in budget_rows
    assert "| recoil (bf16, compiled) | 3 | 1.00 | 3600, 3600 | 36 (36 runs) |" in budget_rows


def test_the_finding_on_runs_that_stand_for_twins_is_listed_once():
    runs = [result(s, [10, 20 + s], algorithm="ivlearn") for s in range(3)]
    notes = {"checks": {"ivlearn/hopper-random+expert": "At the level of bc."}}
    checked = markdown(runs, 20_000, notes=notes).split("## Other cells checked")[1]
    assert checked.count("At the level of bc.") == 1
    assert "- hopper-random+expert, ivlearn (bf16, compiled): 21.0 ± 0.8.\n  At the level of bc." in checked


def test_the_table_lists_the_extensions_and_pairs_the_paper_with_our_label():
    runs = [result(s, [10, 20, 30 + s]) for s in range(3)]
    md = markdown(runs, 30_000, datasets=["hopper-random+expert"])
    assert md.index("Protocol. Methods:") < md.index("## Final score")
    assert "- hopper-random+expert, recoil (bf16, compiled)" in md
    # the paper's ReCOIL goes with our recoil column, which takes the paper algorithm's place
    assert "31.0 ± 0.8 (n=3) [95.04 ± 4.48]" in md
    assert "| recoil |" not in md.split("## Final score")[1].split("\n")[2]


def test_a_cell_apart_from_the_paper_is_listed_with_what_was_checked():
    # the paper's recoil on hopper-medium+expert: 63.26 +- 4.99
    apart = [result(s, [10, 90 + s], dataset="hopper-medium+expert") for s in range(3)]
    close = [result(s, [10, 93 + s]) for s in range(3)]  # 94.0 +- 0.8 against 95.04 +- 4.48
    notes = {"checks": {"recoil/hopper-medium+expert": "Checked the data\n(over two lines).\n\nA second paragraph."}}
    md = markdown(apart + close, 20_000, datasets=["hopper-random+expert", "hopper-medium+expert"], notes=notes)
    section = md.split("## Cells apart from the paper")[1]
    assert ("- hopper-medium+expert, recoil (bf16, compiled): 91.0 ± 0.8 against 63.26 ± 4.99.\n"
            "  Checked the data\n  (over two lines).\n\n  A second paragraph.\n") in section
    assert "hopper-random+expert" not in section
    unchecked = markdown(apart, 20_000, datasets=["hopper-medium+expert"])
    assert "63.26 ± 4.99.\n  Not checked yet." in unchecked


def test_a_finding_on_a_cell_within_the_error_bars_is_listed_apart():
    close = [result(s, [10, 93 + s]) for s in range(3)]  # 94.0 +- 0.8 against 95.04 +- 4.48
    notes = {"checks": {"recoil/hopper-random+expert": "The critics hold."}}
    md = markdown(close, 20_000, datasets=["hopper-random+expert"], notes=notes)
    assert "hopper-random+expert" not in md.split("## Cells apart from the paper")[1].split("## Other cells checked")[0]
    assert ("- hopper-random+expert, recoil (bf16, compiled): 94.0 ± 0.8 against 95.04 ± 4.48.\n  The critics hold."
            in md.split("## Other cells checked")[1])
    unchecked = markdown(close, 20_000, datasets=["hopper-random+expert"])
    assert unchecked.split("## Other cells checked")[1].rstrip().endswith("- none")


def test_findings_are_read_one_section_per_cell(tmp_path):
    (tmp_path / "table1_findings.md").write_text(
        "# Findings\n\nIntro, not a cell.\n\n## recoil/hopper-random+expert\n\nThe critics\nhold.\n\n"
        "## rce/ant-medium+expert\nStill rising.\n")
    notes = read_notes(tmp_path)
    assert notes == {"checks": {"recoil/hopper-random+expert": "The critics\nhold.",
                                "rce/ant-medium+expert": "Still rising."},
                     "checks_file": str(tmp_path / "table1_findings.md")}
    assert read_notes(tmp_path / "nothing here") == {"checks_file": str(tmp_path / "nothing here" / "table1_findings.md")}
    # each table has its own findings: the 300k table's are not the 100k table's
    assert read_notes(tmp_path, "table1-300k") == {"checks_file": str(tmp_path / "table1-300k_findings.md")}
    # the table names the file its findings came from
    md = markdown([result(s, [10, 93 + s]) for s in range(3)], 20_000, datasets=["hopper-random+expert"], notes=notes)
    assert f"checked all the same ({tmp_path / 'table1_findings.md'}):" in md


@pytest.mark.parametrize("text, message", [
    ("## recoil/hopper-random+expert\nA.\n## recoil/hopper-random+expert\nB.\n", "named twice: recoil/hopper-random+expert"),
    ("## recoil on hopper\nA.\n", "'## recoil on hopper' is not '## <algorithm>/<dataset>'"),
    ("## recoil/hopper-random+expert\n\n## rce/ant-medium+expert\nB.\n", "empty sections: recoil/hopper-random+expert"),
])
def test_a_malformed_findings_file_is_refused_with_the_fix(tmp_path, text, message):
    path = tmp_path / "table1_findings.md"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(message)):
        read_findings(path)


def test_disagreement_needs_more_than_both_error_bars():
    group = [result(s, [score]) for s, score in enumerate([80.0, 90.0, 100.0])]  # 90 +- 8.2
    assert not disagrees(group, (100.0, 2.0))  # 10 apart < 8.2 + 2.0
    assert disagrees(group, (100.0, 1.5))  # 10 apart > 8.2 + 1.5


def test_the_budget_projects_the_methods_without_a_timed_run():
    first, second = "python reproduce/table1/run_cost.py", "python reproduce/table1/run_cost.py --algorithms ivlearn"
    costs = {"steps": 20_000,
             "anchors": {first: {"algorithm": "recoil", "task": "hopper", "wall_s": 2520.0},
                         second: {"algorithm": "recoil", "task": "hopper", "wall_s": 2556.0}},
             "summary": {"recoil": {"core_hours_per_run": {"hopper": 0.7}, "core_hours_36_runs": None,
                                    "commands": [first]},
                         "oril": {"core_hours_per_run": {"hopper": 0.2, "halfcheetah": 0.25, "walker2d": 0.25,
                                                         "ant": 0.3}, "core_hours_36_runs": 9.0, "commands": [first]},
                         "ivlearn": {"core_hours_per_run": {"hopper": 0.3, "halfcheetah": 0.25, "walker2d": 0.25,
                                                            "ant": 0.3}, "core_hours_36_runs": 9.9, "commands": [second]}}}
    md = markdown([result(s, [1, 2]) for s in range(3)], 20_000, datasets=["hopper-random+expert"],
                  notes={"costs": costs})
    budget_section = md.split("## Budget")[1].split("## Extensions")[0]
    assert "| oril | hopper 0.20, halfcheetah 0.25, walker2d 0.25, ant 0.30 | 9 |" in budget_section
    assert "| recoil | hopper" not in budget_section  # timed by its own runs
    assert f"- oril: `{first}` (anchor recoil on hopper, 0.70 core-hours per run)" in budget_section
    assert f"- ivlearn: `{second}` (anchor recoil on hopper, 0.71 core-hours per run)" in budget_section


def with_critic(run: dict, q_max_abs: list[float], critic_loss: list[float]) -> dict:
    for evaluation, q, loss in zip(run["evaluations"], q_max_abs, critic_loss):
        evaluation.update(q_max_abs=q, critic_loss=loss)
    return run


def test_a_run_whose_logged_critic_fails_the_settings_rule_is_listed():
    # after the warm-up of 1 / ((1 - 0.99) 0.005) = 20k updates, max |Q| over ten times the bound of 200
    grown = with_critic(result(0, [5] * 10), [210, 270, 420, 710, 1460, 2370, 3200, 3300, 3400, 3630], [50] * 10)
    # up 1.7x on its half-way record past the warm-up: the growth test, left out on one batch's maximum
    held = with_critic(result(1, [5] * 10), [210, 270, 300, 200, 300, 290, 280, 340, 270, 270], [300] * 10)
    assert critic_divergence(grown) == "max |Q| = 2370.0 > 2000 at step 60000"
    assert critic_divergence(held) is None
    assert critic_divergence(result(2, [5] * 10)) is None  # a baseline's log has no critic statistics
    md = markdown([grown, held], 100_000, datasets=["hopper-random+expert"])
    section = md.split("## Critics that diverged")[1].split("##")[0]
    assert "- hopper-random+expert, recoil (bf16, compiled), seed 0: max |Q| = 2370.0 > 2000 at step 60000" in section
    assert "seed 1" not in section
    assert "- none" in markdown([held], 100_000, datasets=["hopper-random+expert"]).split("## Critics that diverged")[1]


def test_columns_follow_the_papers_order_whatever_the_labels():
    """RCE, ORIL, SMODICE, ReCOIL as in the paper's Table 1, a method with results in its label's
    column (an fp32 label sorts after "recoil (bf16, ...)" by name) and others after them."""
    runs = [result(0, [10, 20], algorithm="recoil"), result(0, [10, 20], algorithm="bc"),
            dict(result(0, [10, 20], algorithm="smodice"), precision="fp32")]
    md = markdown(runs, 20_000, datasets=["hopper-random+expert"])
    header = md.split("## Final score")[1].split("\n")[2]
    assert header == "| dataset | rce | oril | smodice (compiled) | recoil (bf16, compiled) | bc (bf16, compiled) |"


def test_the_extension_table_holds_the_cells_the_rule_sends_there():
    """At 300k: the cells still rising at 100k (rce on halfcheetah-medium+expert, one seed run so
    far) and nothing the rule left at 100k; the budget counts the extended cells' runs, not 36."""
    def curve(top: float, steps: int) -> list[float]:
        return [top * (k + 1) * 10_000 / steps for k in range(steps // 10_000)]

    rising = [result(s, curve(60 + s, 100_000), algorithm="rce", dataset="halfcheetah-medium+expert")
              for s in range(3)]
    flat = [result(s, [50.0] * 10, algorithm="rce") for s in range(3)]  # hopper-random+expert
    extension = [result(0, curve(80, 300_000), wall=7200, algorithm="rce", dataset="halfcheetah-medium+expert")]
    md = markdown(rising + flat + extension, 300_000)
    assert "This is the extension table" in md
    final = md.split("## Final score")[1].split("## Every")[0]
    assert final.splitlines()[2] == "| dataset | rce (bf16, compiled) |"
    assert [line.split(" | ")[0] for line in final.splitlines()[4:] if line] == ["| halfcheetah-medium+expert"]
    assert "80.0 ± 0.0 (n=1) [61.14 ± 18.31]" in final
    extensions = md.split("## Extensions")[1].split("##")[0]
    assert "- halfcheetah-medium+expert, rce (bf16, compiled): n=1 (seeds 0)" in extensions
    assert "| rce (bf16, compiled) | 1 | 2.00 | 7200, 7200 | 6 (3 runs) |" in md.split("## Budget")[1]
    # a cell the rule sends there without a run yet is missing; another rising cell shows that
    more = [result(s, curve(40 + s, 100_000), algorithm="rce", dataset="ant-medium+expert") for s in range(3)]
    md = markdown(rising + flat + extension + more, 300_000)
    assert "- ant-medium+expert, rce (bf16, compiled): missing" in md.split("## Extensions")[1]
    assert "| ant-medium+expert | missing [81.18 ± 29.73] |" in md
    assert "6 (3 runs)" not in md and "12 (6 runs)" in md


def write_results(runs, results: list[dict]) -> list:
    """Each result where a sweep writes it (``<runs>/<algorithm>/<dataset>/<stem>.json``); their paths."""
    paths = []
    for run in results:
        path = runs / run["algorithm"] / run["dataset"] / f"{stem_of(run['seed'], run['steps'], run['precision'], run['compile'])}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(run))
        paths.append(path)
    return paths


def test_the_table_defaults_to_the_step_count_most_runs_have_and_its_own_findings(tmp_path):
    runs = tmp_path / "results" / "runs"
    write_results(runs, [result(s, [10, 20, 30 + s]) for s in range(3)] + [result(0, [10, 20, 30, 40, 50])])
    (tmp_path / "results" / "table1_findings.md").write_text("## recoil/hopper-random+expert\nChecked at 30k.\n")
    md, _ = write_table(runs, tmp_path / "results" / "table1")
    assert md.read_text().startswith("# Results at 30000 gradient steps")
    assert "Checked at 30k." in md.read_text()
    md, _ = write_table(runs, tmp_path / "results" / "table1-50k", steps=50_000)
    assert "Checked at 30k." not in md.read_text()
    assert "Not checked yet." in md.read_text()  # 50.0 against the paper's 95.04 ± 4.48


def test_each_cell_shows_the_best_periodic_evaluation_and_the_expert_level():
    """The released code's ``best_eval_returns`` (each seed's best periodic evaluation, meaned over
    seeds) beside the final score, and the expert policy's own level on D4RL's scale: ref_max 2020
    on D4RL's [-20, 3980] is 51.0."""
    runs = [result(0, [10, 60, 30]), result(1, [40, 20, 50])]
    row = next(line for line in markdown(runs, 30_000, datasets=["hopper-random+expert"]).splitlines()
               if line.startswith("| hopper-random+expert | recoil") and "| 2 |" in line)
    cells = [c.strip() for c in row.split("|")]
    assert cells[9:11] == ["55.0 ± 5.0", "51.0"]


def test_goal_conditioned_cells_show_their_final_success_rate_and_locomotion_ones_none():
    goal = "pointmaze-umaze-random+expert"
    runs = [result(s, [10, 20]) for s in range(2)]
    for seed, rate in enumerate((0.5, 0.75)):
        run = result(seed, [10, 20], dataset=goal)
        run["final_evaluation"] = {**run["final_evaluation"], "success_rate": rate}
        runs.append(run)
    md = markdown(runs, 20_000, datasets=["hopper-random+expert", goal])
    rates = md.split("## Final success rate")[1].split("##")[0]
    assert f"| {goal} | 62.5 ± 12.5 (n=2) |" in rates and "hopper" not in rates
    assert "## Final success rate" not in markdown(runs[:2], 20_000, datasets=["hopper-random+expert"])


def test_a_run_is_set_beside_its_table1_cell(tmp_path):
    """The main job's comparison: each method's final score over its seeds from the results
    folder, the paper's number beside; without results, the paper's numbers alone."""
    for seed, final in enumerate([80.0, 90.0]):
        run = result(seed, [50, final])
        run["steps"] = 100_000
        path = tmp_path / "recoil" / "hopper-random+expert" / f"seed{seed}-100000-bf16-compiled.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(run))
    lines = cell_comparison(tmp_path, "hopper-random+expert")
    assert "recoil (bf16, compiled): 85.0 ± 5.0 (D4RL 85.0 ± 5.0, n=2) [paper: 95.04 ± 4.48]" in lines
    assert "smodice: no result here [paper: 101.61 ± 7.69]" in lines
    assert all("no result here" in line for line in cell_comparison(tmp_path / "absent", "hopper-random+expert"))


DAMAGES = {
    "truncated": lambda text, run: text[: len(text) // 2],
    "not an object": lambda text, run: "[]",
    "NaN scores": lambda text, run: json.dumps({**run, "final_evaluation": {**run["final_evaluation"],
                                                                             "normalized_score": float("nan")}}),
    "a score that is text": lambda text, run: json.dumps({**run, "evaluations": [{**run["evaluations"][0],
                                                                                  "d4rl_normalized_score": "high"}]}),
    "no evaluations": lambda text, run: json.dumps({k: v for k, v in run.items() if k != "evaluations"}),
    "another seed's": lambda text, run: json.dumps({**run, "seed": 7}),
    "another dataset's": lambda text, run: json.dumps({**run, "dataset": "walker2d-random+expert"}),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_a_damaged_result_is_named_and_left_out_of_the_table_never_counted(damage, tmp_path, capsys):
    """One checked reader (``read_result``): schema, finite scores, the run its path names. The
    table names the file and leaves it out (its cell says missing); ``imitate-sweep table`` says
    so on stderr and exits 1, and never prints ``nan``."""
    from agents.campaign.cli import main

    runs = tmp_path / "results" / "runs"
    group = [result(s, [10, 20, 30 + s], algorithm="rce", dataset="hopper-medium+expert") for s in range(3)]
    paths = write_results(runs, group)
    paths[1].write_text(DAMAGES[damage](paths[1].read_text(), group[1]))
    with pytest.raises(ResultError, match=re.escape(str(paths[1]))):
        load_results(runs)
    damaged = []
    assert [r["seed"] for r in load_results(runs, damaged)] == [0, 2] and damaged[0].startswith(f"{paths[1]}: ")
    assert main(["table", "--results", str(runs), "--out", str(tmp_path / "table1"), "--datasets",
                 "hopper-medium+expert", "--algorithms", "rce (bf16, compiled)"]) == 1
    out, err = capsys.readouterr()
    assert f"left out of the table as unfinished: {paths[1]}: " in err and "imitate-sweep run" in err
    assert "| hopper-medium+expert | 31.0 ± 1.0 (n=2) [" in out and "nan" not in out  # seeds 0 and 2
