"""The cells of a results table: results grouped by column (an algorithm's label) and row (its
dataset), the twins' rows filled from their runs, the paper's numbers beside, and what each
cell's runs cost; the numbers of a cell (``final_score``, ``last_three``, ...)."""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from agents.campaign.protocol import (EXTENSION_STEPS, PROTOCOL_STEPS, SCALES, final_score, paper_scores,
                                      still_rising)
from agents.campaign.results import load_results
from agents.campaign.runs import twin_cells
from imitate_data import list_datasets

def cell_dataset(result: dict) -> str:
    """The Table 1 row of a result: its dataset, or the dataset under its own setting (a sweep's
    ``dataset_key``), which a result made before that key existed lacks."""
    return result.get("dataset_key", result["dataset"])


def finding_key(result: dict) -> str:
    """The section of the findings file (``read_findings``) on a result's cell."""
    return f"{result['algorithm']}/{cell_dataset(result)}"


def label(result: dict) -> str:
    """The table's column for a result: the algorithm, with its precision when not the default."""
    extra = [result["precision"]] if result["precision"] != "fp32" else []
    extra += ["compiled"] if result.get("compile") else []
    return result["algorithm"] + (f" ({', '.join(extra)})" if extra else "")


def final_success(result: dict) -> float | None:
    """The final evaluation's success rate (else the last periodic one's); None on a task that
    reports no success."""
    return (result["final_evaluation"] or result["evaluations"][-1]).get("success_rate")


def last_three(result: dict, scale: str) -> float:
    return float(np.mean([row[SCALES[scale]] for row in result["evaluations"][-3:]]))


def best_periodic(result: dict, scale: str) -> float:
    """The best of the run's periodic evaluations: what the released ReCOIL code tracks and
    prints as ``best_eval_returns`` (there every 5k steps over 10 episodes)."""
    return max(row[SCALES[scale]] for row in result["evaluations"])


def expert_level(result: dict) -> float:
    """The expert policy's own score on D4RL's scale: its mean return over the 100 seeded episodes
    that set ``ref_max_score`` at build time (100 on ours by definition). The expert split is 1000
    transitions of that policy: the level the methods imitate, a ceiling for a cell whose paper
    score lies above it (the paper's experts are D4RL's)."""
    (_, ref_max), (d4rl_min, d4rl_max) = result["reference_scores"]["ours"], result["reference_scores"]["d4rl"]
    return 100 * (ref_max - d4rl_min) / (d4rl_max - d4rl_min)


class RunCost(NamedTuple):
    algorithm: str  # the table's column label
    runs: int  # runs timed: those at the step count that did not resume
    core_hours: float  # their median wall time per run (one run holds one core)
    fastest_s: float
    slowest_s: float
    table_runs: int  # the runs that fill its cells x 3 seeds (fewer where twins share runs)


def budget(results: list[dict], steps: int, cells_per_column: dict[str, int] | None = None) -> list[RunCost]:
    """Per algorithm, the wall time of its runs at ``steps`` that did not resume (a resumed
    run's time covers only its last part). Its table runs fill ``cells_per_column[label]``
    cells, by default the 12 datasets with a task's twins (``twin_cells``) counted once."""
    rows = []
    for algorithm in sorted({label(r) for r in results}):
        walls = [r["wall_time_s"] for r in results if label(r) == algorithm and r["steps"] == steps
                 and not r.get("resumed_from_step") and r.get("wall_time_s")]
        if walls:
            example = next(r for r in results if label(r) == algorithm)
            twins = {frozenset([dataset, *twin_cells(example | {"dataset": dataset, "sizes": None})])
                     for dataset in list_datasets()}
            cells = len(twins) if cells_per_column is None else cells_per_column.get(algorithm, 0)
            rows.append(RunCost(algorithm, len(walls), float(np.median(walls)) / 3600, min(walls), max(walls),
                                3 * cells))
    return rows


def mean_std(values: list[float], digits: int = 1) -> str:
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


class Cells(NamedTuple):
    """A table's cells at one step count, as ``markdown`` and ``figure`` lay them out."""
    groups: dict[tuple[str, str], list[dict]]  # (column, dataset) -> its runs, seed order
    columns: list[str]
    rows: list[str]
    paper: dict[tuple[str, str], tuple[float, float]]
    shared: dict[tuple[str, str], str]  # a twin cell -> the dataset whose runs fill it
    extended: list[tuple[str, str]] | None  # in the extension table: the cells its rule sends there


def rising_cells(cells: Cells) -> list[tuple[str, str]]:
    """The (column, dataset) cells of ``cells`` still rising at their last step (``still_rising``)."""
    return [(a, d) for (a, d), group in sorted(cells.groups.items())
            if a in cells.columns and d in cells.rows and still_rising(group)]


def table_cells(results: list[dict], steps: int, algorithms: list[str] | None, datasets: list[str] | None) -> Cells:
    """The cells at ``steps``. The extension table (``EXTENSION_STEPS``) holds the cells that
    the rule sends there from the protocol's length, and any others run to its length: only
    their columns and rows unless ``algorithms`` or ``datasets`` are given."""
    extended = (rising_cells(table_cells(results, PROTOCOL_STEPS, algorithms, datasets))
                if steps == EXTENSION_STEPS else None)
    algorithm_of = {label(r): r["algorithm"] for r in results}  # the extended cells' labels too
    results = [r for r in results if r["steps"] == steps]
    paper_by_algorithm, _ = paper_scores()
    cells: dict[tuple[str, str], list[dict]] = {}
    for result in sorted(results, key=lambda r: r["seed"]):
        cells.setdefault((label(result), cell_dataset(result)), []).append(result)
    # A cell without runs of its own shows those of a twin dataset (the first in the table's order).
    shared: dict[tuple[str, str], str] = {}
    own = sorted(cells, key=lambda key: (list_datasets() + [key[1]]).index(key[1]))
    for column, dataset in own:
        for twin in twin_cells(cells[(column, dataset)][0]):
            if (column, twin) not in cells:
                cells[(column, twin)], shared[(column, twin)] = cells[(column, dataset)], dataset
    # A column is a label ("recoil (bf16, compiled)"); the paper's number goes with its algorithm,
    # and a paper algorithm gets a column of its own only while no result of it exists. Columns
    # follow the paper's order (RCE, ORIL, SMODICE, ReCOIL), other algorithms after them.
    paper_algorithms = list(dict.fromkeys(a for a, _ in paper_by_algorithm))
    algorithm_of = {a: a for a in paper_algorithms} | algorithm_of
    paper = {(column, dataset): paper_by_algorithm[(algorithm, dataset)]
             for column, algorithm in algorithm_of.items() for _, dataset in paper_by_algorithm
             if (algorithm, dataset) in paper_by_algorithm}
    found = sorted({a for a, _ in cells})
    with_results = {algorithm_of[f] for f in found}
    paper_order = {a: i for i, a in enumerate(paper_algorithms)}
    # The extension table's columns and rows are those of its cells; the protocol table's, all.
    present = set(cells) | set(extended or [])
    shown = (sorted({a for a, _ in present}) if extended is not None
             else [a for a in paper_algorithms if a not in with_results] + found)
    columns = algorithms or sorted(shown, key=lambda c: (paper_order.get(algorithm_of[c], len(paper_order)), c))
    rows = datasets or list_datasets() + sorted({d for _, d in cells} - set(list_datasets()))
    if extended is not None:
        rows = datasets or [d for d in rows if any(r == d for _, r in present)]
    return Cells(cells, columns, rows, paper, shared, extended)


def cell_comparison(results_root: Path, dataset: str, steps: int = PROTOCOL_STEPS) -> list[str]:
    """Lines that set a run on ``dataset`` beside Table 1's cell: each method's final score over
    its seeds at ``steps`` (ours and D4RL's scale) from the results under ``results_root``, with
    the paper's number where it has one; the paper's numbers alone where no result is there."""
    results = load_results(results_root) if Path(results_root).is_dir() else []
    table = table_cells(results, steps, None, [dataset])
    lines = []
    for column in table.columns:
        group = table.groups.get((column, dataset))
        paper = table.paper.get((column, dataset))
        if not group and not paper:
            continue
        ours = (f"{mean_std([final_score(r, 'ours') for r in group])} (D4RL {mean_std([final_score(r, 'd4rl') for r in group])},"
                f" n={len(group)})" if group else "no result here")
        lines.append(f"{column}: {ours}" + (" [paper: {:.2f} ± {:.2f}]".format(*paper) if paper else ""))
    return lines
