"""The Table 1 numbers kept by hand, beside `results/table1.md` which `imitate-sweep table`
writes: the README's summary (its "## Results") and docs/table1.md's table of every seed (its
"## Final scores"). Every number in them must be the one the committed result files give."""
from __future__ import annotations

import re
from pathlib import Path

from agents.campaign.cells import cell_dataset, finding_key, mean_std
from agents.campaign.protocol import FINDINGS, final_score, paper_scores, read_findings
from agents.campaign.results import load_results
from imitate_data import list_datasets

ROOT = Path(__file__).resolve().parents[1]
STEPS = 100_000
COLUMN = re.compile(r"`(\w+)` \((\w+)\)")  # "`recoil` (bf16)"
README, TABLE1 = ROOT / "README.md", ROOT / "docs" / "table1.md"


def section(path: Path, heading: str) -> str:
    text = path.read_text()
    return text[text.index(f"\n## {heading}\n"):].split("\n## ")[1]


def markdown_table(text: str, per_seed: bool) -> tuple[list[tuple[str, str]], list[list[str]]]:
    """The (algorithm, precision) of each method column, and the rows' cells, of the first
    Markdown table in ``text`` (``per_seed``: each method's column is followed by its seeds')."""
    lines = [line for line in text.splitlines() if line.startswith("| ")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    methods = [COLUMN.fullmatch(cell).groups() for cell in (header[1::2] if per_seed else header[1:])]
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[1:]]
    return methods, rows


def seed_table() -> tuple[list[tuple[str, str]], list[list[str]]]:
    """docs/table1.md's table of every seed (the methods of Table 1 and their rows)."""
    return markdown_table(section(TABLE1, "Final scores"), per_seed=True)


def expected(results: list[dict], paper: tuple[float, float] | None) -> tuple[str, str]:
    """A method's two cells for one dataset in the table of every seed: "mean ± std [paper]" and the seeds."""
    by_seed = {r["seed"]: final_score(r, "d4rl") for r in results}
    bracket = f" [{paper[0]:.2f} ± {paper[1]:.2f}]" if paper else ""
    if not by_seed:
        return ("-" + bracket if paper else ""), ""
    summary = mean_std(list(by_seed.values()))
    if len(by_seed) < 3:
        summary += f" (seed{'s' if len(by_seed) > 1 else ''} {', '.join(str(s) for s in sorted(by_seed))})"
    seeds = ", ".join(f"{by_seed[s]:.1f}" if s in by_seed else "-" for s in range(3))
    return summary + bracket, seeds


def results_of(pool: list[dict], algorithm: str, precision: str, dataset: str) -> list[dict]:
    return [r for r in pool if r["algorithm"] == algorithm and r["precision"] == precision
            and r["steps"] == STEPS and cell_dataset(r) == dataset]


def test_every_number_of_the_table_of_every_seed_is_the_result_files():
    methods, rows = seed_table()
    paper, _ = paper_scores()
    current, superseded = load_results(ROOT / "results/runs"), load_results(ROOT / "results/superseded")
    assert len(rows) >= 12
    wrong = []
    for row in rows:
        name = row[0]
        is_superseded = "superseded" in name
        dataset = name.split(" (")[0]
        pool = superseded if is_superseded else current
        for column, (algorithm, precision) in enumerate(methods):
            results = results_of(pool, algorithm, precision, dataset)
            cells = row[1 + 2 * column: 3 + 2 * column]
            if is_superseded and not results:
                want = ("", "")
            else:
                want = expected(results, None if is_superseded else paper.get((algorithm, dataset)))
            if tuple(cells) != want:
                wrong.append(f"{name}, {algorithm}: docs/table1.md {cells}, result files {list(want)}")
    assert not wrong, "\n".join(wrong)


def test_the_readme_summary_is_the_result_files():
    """The README's summary: the four Table 1 methods on the twelve cells, each "mean ± std [paper]",
    the same methods as docs/table1.md's."""
    methods, rows = markdown_table(section(README, "Results"), per_seed=False)
    assert methods == seed_table()[0]
    assert [row[0] for row in rows] == list(list_datasets())
    paper, _ = paper_scores()
    current = load_results(ROOT / "results/runs")
    wrong = [f"{row[0]}, {algorithm}: README {cell}, result files {want}"
             for row in rows for (algorithm, precision), cell in zip(methods, row[1:])
             if cell != (want := expected(results_of(current, algorithm, precision, row[0]),
                                          paper.get((algorithm, row[0])))[0])]
    assert not wrong, "\n".join(wrong)


def test_the_table1_page_counts_the_finished_runs():
    counts = dict(re.findall(r"(\w+) (\d+) of 36", section(TABLE1, "Against the paper")[:300]))
    assert sorted(counts) == ["oril", "rce", "recoil", "smodice"]
    results = load_results(ROOT / "results/runs")
    for algorithm, count in counts.items():
        finished = {(r["dataset"], r["seed"]) for r in results if r["algorithm"] == algorithm and r["steps"] == STEPS}
        assert len(finished) == int(count), algorithm


def test_every_finished_cell_has_a_finding_and_every_finding_a_cell():
    """A Table 1 method's cell whose three seeds have finished has its section in
    results/table1_findings.md (what `imitate-sweep table` prints under the cell), and no
    section names a cell without results."""
    seeds: dict[str, set[int]] = {}
    for r in load_results(ROOT / "results/runs"):
        if r["steps"] == STEPS:
            seeds.setdefault(finding_key(r), set()).add(r["seed"])
    methods = {algorithm for algorithm, _ in seed_table()[0]}
    finished = {key for key, found in seeds.items() if key.split("/")[0] in methods and len(found) == 3}
    findings = read_findings(ROOT / "results" / FINDINGS)
    assert sorted(finished - set(findings)) == []
    assert sorted(set(findings) - set(seeds)) == []
