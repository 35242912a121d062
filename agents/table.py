"""The results table of a sweep: whatever ``results/runs/**.json`` holds, aggregated over seeds
into Markdown and a figure, with the paper's Table 1 beside (``agents/paper_table1.json``).

Reads JSON only (no Ray, no checkpoints), so it runs anywhere the results are, e.g. after
``git pull`` of results made on a cluster."""
from __future__ import annotations

import dataclasses
import json
import math
import re
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agents.loop import expert_split_twins
from agents.recoil import ReCOIL, critic_diverged, critic_warmup
from agents.registry import ALGORITHMS
from imitate_data import DatasetSizes, atomic_file, list_datasets

PAPER_TABLE = Path(__file__).with_name("paper_table1.json")
SCALES = {"d4rl": "d4rl_normalized_score", "ours": "normalized_score"}
# The protocol's reference rows run at one length: the 300k rule is for the Table 1 methods.
REFERENCE_ROWS = ("bc", "ivlearn")
# The protocol's length, and its extension's: a cell still rising at the first runs to the second.
PROTOCOL_STEPS, EXTENSION_STEPS = 100_000, 300_000


def paper_scores() -> tuple[dict[tuple[str, str], tuple[float, float]], str]:
    """{(algorithm, dataset): (mean, std)} of the paper's Table 1 (D4RL scale), and its citation."""
    table = json.loads(PAPER_TABLE.read_text())
    scores = {(table["algorithms"][column], dataset): tuple(value)
              for dataset, row in table["scores"].items() for column, value in row.items()}
    return scores, table["source"]


def stem_of(seed: int, steps: int, precision: str, compile: bool) -> str:
    """The name of a run's folder and result file: fp32, the default, keeps the short name; other
    settings name themselves, so that fp32, bf16 and compiled runs never overwrite each other."""
    return f"seed{seed}-{steps}" + ("" if precision == "fp32" else f"-{precision}") + ("-compiled" if compile else "")


def key_of(dataset: str, sizes: DatasetSizes) -> str:
    """A run's dataset folder: a non-canonical size (a test or benchmark variant) gets its
    namespace appended, so that it can never pass for the protocol's dataset in a table."""
    return dataset if sizes.is_canonical else f"{dataset}@{sizes.namespace}"


class ResultError(ValueError):
    """A result file that cannot be used: unreadable, not a result, scores that are not finite, or
    another run's than its path names. It counts as unfinished (``imitate-sweep run`` sets it
    aside and runs the run again)."""


# What the table and the sweep read of every result, with its type; the others are optional.
_REQUIRED = {"algorithm": str, "dataset": str, "seed": int, "steps": int, "precision": str, "eval_every": int,
             "eval_episodes": int, "final_episodes": int, "evaluations": list, "last_evaluation": dict,
             "final_evaluation": (dict, type(None)), "wall_time_s": (int, float)}
_OPTIONAL = {"compile": bool, "options": dict, "config": dict, "sizes": (dict, type(None)), "dataset_key": str,
             "resumed_from_step": (int, type(None)), "continued_from": (str, type(None))}
SCORE_KEYS = ("normalized_score", "d4rl_normalized_score")


def check_result(result: object, path: Path) -> dict:
    """``result`` if the table can use it as the result at ``path`` (``<results>/<algorithm>/<dataset
    key>/<stem>.json``): its fields of the right types, every score finite, and the run it records
    the one its path names; else a ``ResultError`` naming ``path`` and what is wrong."""
    def bad(why: str) -> ResultError:
        return ResultError(f"{path}: {why}")

    if not isinstance(result, dict):
        raise bad(f"it holds a JSON {type(result).__name__}, not a result")
    for fields, required in ((_REQUIRED, True), (_OPTIONAL, False)):
        for key, kind in fields.items():
            if key not in result:
                if required:
                    raise bad(f"it has no {key!r}")
                continue
            if isinstance(result[key], bool) and kind is not bool or not isinstance(result[key], kind):
                raise bad(f"its {key} is {result[key]!r}, not of the type a result holds")
    rows = [("final_evaluation", result["final_evaluation"]), ("last_evaluation", result["last_evaluation"])]
    rows += [(f"evaluation {k}", row) for k, row in enumerate(result["evaluations"])]
    for where, row in rows:
        if row is None:
            continue
        scores = [row.get(key) if isinstance(row, dict) else None for key in SCORE_KEYS]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in scores):
            raise bad(f"the scores of its {where} are {scores}, not finite numbers")
        if where != "final_evaluation" and not isinstance(row.get("step"), int):
            raise bad(f"its {where} has no step")
    try:
        sizes = DatasetSizes(**result["sizes"]) if result.get("sizes") else DatasetSizes()
    except (TypeError, ValueError) as e:
        raise bad(f"its sizes are not a dataset's ({e})") from None
    key = key_of(result["dataset"], sizes)
    if result.get("dataset_key", key) != key:
        raise bad(f"its dataset_key {result['dataset_key']!r} is not {key!r}, its dataset's and sizes'")
    named = (path.parent.parent.name, path.parent.name, path.stem)
    recorded = (result["algorithm"], key,
                stem_of(result["seed"], result["steps"], result["precision"], result.get("compile", False)))
    if named != recorded:
        raise bad(f"it records the run {'/'.join(recorded)}, not the {'/'.join(named)} its path names")
    return result


def read_result(path: Path) -> dict:
    """The result in ``path``, checked (``check_result``); a missing file raises FileNotFoundError,
    anything else that cannot be used a ``ResultError`` naming the file."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ResultError(f"{path}: it cannot be read as JSON ({e})") from None
    return check_result(result, path)


def load_results(root: Path, damaged: list[str] | None = None) -> list[dict]:
    """Every result under ``root`` (``read_result``). One that cannot be used raises its
    ``ResultError``, or, with ``damaged`` given, is left out and described there."""
    results = []
    for path in sorted(Path(root).glob("*/*/*.json")):
        try:
            results.append(read_result(path))
        except ResultError as e:
            if damaged is None:
                raise
            damaged.append(str(e))
    return results


def cell_dataset(result: dict) -> str:
    """The Table 1 row of a result: its dataset, or the dataset under its own setting (a sweep's
    ``dataset_key``), which a result made before that key existed lacks."""
    return result.get("dataset_key", result["dataset"])


def twin_cells(result: dict) -> list[str]:
    """The rows whose runs ``result``'s run stands for (``agents.loop.expert_split_twins``): a
    task's other compositions, for a run that reads the expert split only."""
    sizes = DatasetSizes(**result["sizes"]) if result.get("sizes") else DatasetSizes()
    twins = expert_split_twins(ALGORITHMS[result["algorithm"]], result["dataset"], result.get("options", {}), sizes)
    return [twin if sizes.is_canonical else f"{twin}@{sizes.namespace}" for twin in twins]


def finding_key(result: dict) -> str:
    """The section of the findings file (``read_findings``) on a result's cell."""
    return f"{result['algorithm']}/{cell_dataset(result)}"


def label(result: dict) -> str:
    """The table's column for a result: the algorithm, with its precision when not the default."""
    extra = [result["precision"]] if result["precision"] != "fp32" else []
    extra += ["compiled"] if result.get("compile") else []
    return result["algorithm"] + (f" ({', '.join(extra)})" if extra else "")


def final_score(result: dict, scale: str) -> float:
    """The final evaluation's score where the run made one, else the last periodic evaluation's."""
    final = result["final_evaluation"] or result["last_evaluation"]
    return final[SCALES[scale]]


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


PROTOCOL = """Protocol. Methods: `recoil` (the Table 1 method, per-task settings of
`agents.recoil.TASK_SETTINGS` chosen by the divergence rule from critic-only runs, never from
returns, or per dataset in `agents.recoil.DATASET_SETTINGS` where its critics diverged under its
task's setting and the rule chose again on that dataset; those first runs are in
results/superseded/), `smodice`, `oril`, `rce` with the released hyperparameters; reference rows
""" + " and ".join(f"`{name}`" for name in REFERENCE_ROWS) + """ (on the expert split only: their runs on one of
a task's datasets stand for the other two). 100k gradient steps per run (the released code runs
1M; `recoil` is the only method with a learning-rate schedule, its actor's cosine decay, which in
these runs spanned the run's length rather than the released 1M), an evaluation every 10k steps
over 10 episodes and a final evaluation over 50 seeded episodes; seeds 0, 1, 2 per cell.
Precision, one per method over all its cells: `recoil` in bf16 autocast with float32 value heads
(scores unchanged against fp32 on hopper: results/precision/recoil-20000.md), in native bf16
kernels (AMX, or AVX-512-BF16) or, on AVX2-only cores, with emulated bf16 products
(agents/bf16.py: the same arithmetic up to the order of float32 sums; a run's JSON says which in
`bf16_products`, absent from the runs that finished before it, all on AMX cores); the others in
fp32, chosen when autocast's own bf16 kernels on AVX2-only cores ran 14-19x slower than fp32
(benchmarks/bench_precision.py). A cell whose mean curve is still rising at the last step (last
evaluation above the one before by more than the seeds' std at the last evaluation) is run to
300k steps for that method and reported at both lengths
(`extensions` below). Data: this package's Gymnasium v5 datasets from its SAC policy zoo, not
D4RL's."""


def still_rising(group: list[dict]) -> bool:
    """The protocol's rule for a 300k extension: the seeds' mean at the last periodic evaluation
    exceeds their mean at the one before by more than their std at the last (the same on either
    scale: both are affine in the return). The reference rows run at one length."""
    if group[0]["algorithm"] in REFERENCE_ROWS or len(group[0]["evaluations"]) < 2:
        return False
    last = [r["evaluations"][-1]["normalized_score"] for r in group]
    before = [r["evaluations"][-2]["normalized_score"] for r in group]
    return float(np.mean(last) - np.mean(before)) > float(np.std(last))


def critic_divergence(result: dict) -> str | None:
    """Why a ``recoil`` run's critic diverged by the settings rule (``agents.recoil.critic_diverged``)
    applied, as the rule is, at every record (the first that fails is the one given) on the critic
    statistics the run logged at each periodic evaluation (the critic loss and max |Q| of one
    batch), or None. Those records are coarser than the rule's critic-only ones (one batch every
    10k updates, not the largest of 5k batches), so the rule's growth test (max |Q| up 1.25x on
    its half-way record) is left out: on one batch's maximum it fires on noise (it would flag
    seed 0 on ant-random+expert, where the critic-only rule passed). What remains (not finite,
    the loss up tenfold, max |Q| over ten times its bound) says the task's setting does not hold
    on this dataset for this seed; no flag proves nothing finer."""
    evaluations = result["evaluations"]
    if result["algorithm"] != "recoil" or not all("q_max_abs" in e for e in evaluations):
        return None
    config = dataclasses.asdict(ReCOIL.Config()) | result.get("config", {})
    steps, q_max_abs, critic_loss = ([e[k] for e in evaluations] for k in ("step", "q_max_abs", "critic_loss"))
    for end in range(1, len(evaluations) + 1):
        reason = critic_diverged(steps[:end], q_max_abs[:end], critic_loss[:end], config["expert_q"],
                                 critic_warmup(config["gamma"], config["tau"]),
                                 growth=math.inf)
        if reason is not None:
            return reason
    return None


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


def disagrees(group: list[dict], paper: tuple[float, float]) -> bool:
    """The protocol's test of a cell against the paper: the means (D4RL scale) differ by more
    than both error bars together (our std over seeds plus the paper's)."""
    finals = [final_score(r, "d4rl") for r in group]
    return abs(float(np.mean(finals)) - paper[0]) > float(np.std(finals)) + paper[1]


_SECTION = re.compile(r"^## (\S+)$", re.MULTILINE)


def read_findings(path: Path) -> dict[str, str]:
    """{"<algorithm>/<dataset>": text} from a findings file: one ``## <algorithm>/<dataset>``
    section per cell, whose text (Markdown, any number of lines) says what its runs show and
    what was checked. A heading that is not one name, a name given twice and an empty section
    are errors."""
    text = path.read_text()
    parts = _SECTION.split(text)  # [preamble, name, body, name, body, ...]
    named = parts[1::2]
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    if len(named) != len(headings):
        bad = next(h for h in headings if not _SECTION.fullmatch(h))
        raise ValueError(f"{path}: heading {bad!r} is not '## <algorithm>/<dataset>'; fix the heading")
    repeated = sorted({key for key in named if named.count(key) > 1})
    if repeated:
        raise ValueError(f"{path}: sections named twice: {', '.join(repeated)}; merge them into one")
    findings = {key: body.strip() for key, body in zip(named, parts[2::2])}
    empty = [key for key, body in findings.items() if not body]
    if empty:
        raise ValueError(f"{path}: empty sections: {', '.join(empty)}; write the finding or drop the heading")
    return findings


def findings_file(table: str) -> str:
    """The findings file of the table written to ``<table>.md``: each table has its own, since
    what was checked on a cell's runs at one length says nothing of its runs at another."""
    return f"{table}_findings.md"


FINDINGS = findings_file("table1")  # the protocol table's


def read_notes(path: Path | None, table: str = "table1") -> dict:
    """``{"checks": read_findings(<table>_findings.md) where it exists, "checks_file": its path,
    "costs": run_cost.json where it exists}`` from the files beside the results."""
    if path is None:
        return {}
    findings = path / findings_file(table)
    notes: dict = {"checks_file": str(findings)}
    if findings.exists():
        notes["checks"] = read_findings(findings)
    if (path / "run_cost.json").exists():
        notes["costs"] = json.loads((path / "run_cost.json").read_text())
    return notes


def _mean_std(values: list[float], digits: int = 1) -> str:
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


def _cells(results: list[dict], steps: int, algorithms: list[str] | None, datasets: list[str] | None) -> Cells:
    """The cells at ``steps``. The extension table (``EXTENSION_STEPS``) holds the cells that
    the rule sends there from the protocol's length, and any others run to its length: only
    their columns and rows unless ``algorithms`` or ``datasets`` are given."""
    extended = (rising_cells(_cells(results, PROTOCOL_STEPS, algorithms, datasets))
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


def markdown(results: list[dict], steps: int, algorithms: list[str] | None = None,
             datasets: list[str] | None = None, command: str | None = None, notes: dict | None = None) -> str:
    """The results file. ``notes`` (``read_notes``): what each cell's runs show and what was
    checked, and ``reproduce/table1/run_cost.py``'s projected costs."""
    notes = notes or {}
    table = _cells(results, steps, algorithms, datasets)
    cells, columns, rows, paper, shared, extended = table
    _, source = paper_scores()
    used = [r for key, group in cells.items() if key not in shared for r in group]
    finals = sorted({r["final_episodes"] for r in used})
    protocol = sorted({(r["eval_every"], r["eval_episodes"]) for r in used})

    def of(algorithm: str, dataset: str) -> str:
        return f", runs of {shared[(algorithm, dataset)]}" if (algorithm, dataset) in shared else ""

    def absent(algorithm: str, dataset: str) -> str:
        return "not extended" if extended is not None and (algorithm, dataset) not in extended else "missing"

    lines = [f"# Results at {steps} gradient steps", "", PROTOCOL, ""]
    if extended is not None:
        lines += [f"This is the extension table: the cells still rising at {PROTOCOL_STEPS} steps by the rule "
                  f"(the {PROTOCOL_STEPS}-step table's \"Extensions\"), run to {steps} steps for that method. "
                  "\"not extended\": a cell the rule leaves at "
                  f"{PROTOCOL_STEPS} steps.", ""]
    if command:
        lines += [f"`{command}`", ""]
    lines += [
        f"{len(used)} runs. Scores are normalized returns on D4RL's reference scores (\"D4RL\", the paper's "
        "scale) and on this package's measured reference scores (\"ours\"). \"final\": the final evaluation "
        f"after the last step over {' or '.join(map(str, finals)) or '?'} seeded episodes (a run made without "
        "one counts its last periodic evaluation); periodic evaluations every "
        f"{', '.join(f'{e} steps over {k} episodes' for e, k in protocol) or '?'}. mean ± std over seeds "
        "(std with ddof 0), n = seeds. [paper]: " + source + " The paper's data are D4RL's; ours are "
        "Gymnasium v5 data from this package's policy zoo, so the comparison is indicative. "
        "\"missing\": no result yet. \"runs of\" another dataset: the runs of a method that reads the expert split "
        "only, which a task's datasets share, stand for its runs on the task's other datasets "
        "(`agents.loop.expert_split_twins`).", "",
        "## Final score, D4RL scale, [paper]", "",
        "| dataset | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for dataset in rows:
        row = []
        for algorithm in columns:
            group = cells.get((algorithm, dataset))
            text = (f"{_mean_std([final_score(r, 'd4rl') for r in group])} (n={len(group)}{of(algorithm, dataset)})"
                    if group else absent(algorithm, dataset))
            if (algorithm, dataset) in paper:
                text += " [{:.2f} ± {:.2f}]".format(*paper[(algorithm, dataset)])
            row.append(text)
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    with_success = [(a, d) for d in rows for a in columns
                    if cells.get((a, d)) and all(final_success(r) is not None for r in cells[(a, d)])]
    rated = [a for a in columns if any(column == a for column, _ in with_success)]
    if with_success:
        lines += ["", "## Final success rate, % of episodes that end at the goal", "",
                  "On the goal-conditioned tasks: the fraction of the final evaluation's episodes whose last step "
                  "reports success, mean ± std over seeds.", "",
                  "| dataset | " + " | ".join(rated) + " |", "|---" * (len(rated) + 1) + "|"]
        for dataset in dict.fromkeys(d for _, d in with_success):
            lines.append(f"| {dataset} | " + " | ".join(
                f"{_mean_std([100 * final_success(r) for r in cells[(a, dataset)]])} (n={len(cells[(a, dataset)])})"
                if (a, dataset) in with_success else "missing" for a in rated) + " |")
    lines += ["", "## Every cell with results", "",
              "\"best periodic\": each seed's best periodic evaluation, the released ReCOIL code's `best_eval_returns`, "
              "which the paper may report (it does not say); the table's number is the final score. \"expert\": the "
              "expert policy's own score (its 100 seeded episodes at build time): the level of the demonstrations, "
              "where the paper's D4RL experts may stand higher.", "",
              "| dataset | algorithm | n | final, D4RL | final, ours | per seed (D4RL) | last 3 evaluations, D4RL "
              "| last 3 evaluations, ours | best periodic, D4RL | expert, D4RL | paper (D4RL) |", "|---" * 11 + "|"]
    for dataset in rows:
        for algorithm in columns:
            group = cells.get((algorithm, dataset))
            p = "{:.2f} ± {:.2f}".format(*paper[(algorithm, dataset)]) if (algorithm, dataset) in paper else ""
            if not group:
                continue  # marked missing above
            seeds = ", ".join(f"{final_score(r, 'd4rl'):.1f} (seed {r['seed']})" for r in group)
            lines.append(f"| {dataset} | {algorithm} | {len(group)}{of(algorithm, dataset)} | {_mean_std([final_score(r, 'd4rl') for r in group])} "
                         f"| {_mean_std([final_score(r, 'ours') for r in group])} | {seeds} "
                         f"| {_mean_std([last_three(r, 'd4rl') for r in group])} "
                         f"| {_mean_std([last_three(r, 'ours') for r in group])} "
                         f"| {_mean_std([best_periodic(r, 'd4rl') for r in group])} | {expert_level(group[0]):.1f} | {p} |")
    lines += ["", "## Budget", "",
              "Wall time of the runs that did not resume (a resumed run's covers only its last part), on the "
              "machine that made each (see each JSON's `host`): the median, the fastest and the slowest, and what "
              + ("the runs of a method's extended cells x 3 seeds cost at the median." if extended is not None else
                 "the runs of a method's 12 cells x 3 seeds cost at the median (36 runs, or fewer where its runs on "
                 "one of a task's datasets stand for the others)."), "",
              "| algorithm | runs timed | core-hours per run | fastest, slowest (s) | core-hours for its table runs |",
              "|---|---|---|---|---|"]
    timed = budget(used, steps, None if extended is None else
                   {column: sum(1 for a, _ in extended if a == column) for column in columns})
    lines += [f"| {t.algorithm} | {t.runs} | {t.core_hours:.2f} | {t.fastest_s:.0f}, {t.slowest_s:.0f} "
              f"| {t.table_runs * t.core_hours:.0f} ({t.table_runs} runs) |" for t in timed]
    costs = notes.get("costs")
    if costs and costs["steps"] == steps:
        timed_algorithms = {next(r["algorithm"] for r in used if label(r) == t.algorithm) for t in timed}
        projected = {a: s for a, s in costs["summary"].items() if a not in timed_algorithms}
        if projected:
            lines += ["", "Projected for the methods without a timed run (`reproduce/table1/run_cost.py`, results/run_cost.json): "
                      "each run's parts timed on each task's random+expert cell, in rounds that also time an anchor "
                      "method whose committed runs give its real cost; a cost is that times the median over rounds of "
                      "the run's projection over the anchor's:",
                      "", "| algorithm | core-hours per run, by task | core-hours for 36 runs |", "|---|---|---|"]
            lines += [f"| {a} | " + ", ".join(f"{t} {h:.2f}" for t, h in s["core_hours_per_run"].items())
                      + f" | {s['core_hours_36_runs']:.0f} |" for a, s in projected.items()
                      if s["core_hours_36_runs"] is not None]
            measured_by: dict[str, list[str]] = {}
            for a, s in projected.items():
                for command in s["commands"]:
                    measured_by.setdefault(command, []).append(a)
            lines += ["", "Measured by:"]
            for command, algorithms in measured_by.items():
                anchor = costs["anchors"][command]
                lines.append(f"- {', '.join(algorithms)}: `{command}` (anchor {anchor['algorithm']} on "
                             f"{anchor['task']}, {anchor['wall_s'] / 3600:.2f} core-hours per run)")
    lines += ["", "## Extensions", ""]
    if extended is None:
        lines += ["Cells of the Table 1 methods still rising at the last step by the protocol's rule (run to "
                  f"{EXTENSION_STEPS} steps for that method; the reference rows, {', '.join(REFERENCE_ROWS)}, run at "
                  "one length):", ""]
        lines += [f"- {d}, {a}" for a, d in rising_cells(table)]
    else:
        lines += [f"Cells still rising at {PROTOCOL_STEPS} steps by the protocol's rule, and their runs here:", ""]
        lines += [f"- {d}, {a}: " + (f"n={len(cells[(a, d)])} (seeds {', '.join(str(r['seed']) for r in cells[(a, d)])})"
                                     if (a, d) in cells else "missing") for a, d in extended]
    if lines[-1] == "":
        lines.append("- none")
    diverged = [(d, r, critic_divergence(r)) for d in rows for a in columns for r in cells.get((a, d), [])]
    lines += ["", "## Critics that diverged", "",
              "Runs whose logged critic statistics (at each periodic evaluation) fail the divergence rule that "
              "chose the settings on random+expert (`agents.recoil.critic_diverged`, without its growth test, "
              "which one batch's max |Q| is too noisy for): on these datasets the task's setting does not hold.", ""]
    lines += [f"- {d}, {label(r)}, seed {r['seed']}: {why}" for d, r, why in diverged if why] or ["- none"]
    checks = notes.get("checks", {})
    checks_file = notes.get("checks_file", FINDINGS)
    with_results = [(a, d, cells[(a, d)]) for d in rows for a in columns if (a, d) in cells]
    apart = [(a, d, group) for a, d, group in with_results
             if (a, d) in paper and disagrees(group, paper[(a, d)])]

    def against_paper(a: str, d: str, group: list[dict]) -> str:
        ours = _mean_std([final_score(r, 'd4rl') for r in group])
        return f"{ours} against " + "{:.2f} ± {:.2f}".format(*paper[(a, d)]) if (a, d) in paper else ours

    def finding(heading: str, text: str) -> list[str]:
        # the finding's own lines, indented, continue the bullet in Markdown
        return [f"- {heading}"] + [f"  {line}" if line else "" for line in text.splitlines()]

    lines += ["", "## Cells apart from the paper", "",
              "Where our mean and the paper's differ by more than both error bars together (D4RL scale), and "
              f"what was checked ({checks_file}):", ""]
    lines += [line for a, d, group in apart
              for line in finding(f"{d}, {a}: {against_paper(a, d, group)}.",
                                  checks.get(finding_key(group[0]), "Not checked yet."))] or ["- none"]
    # A finding also documents a cell within the paper's error bars (a diverging critic, a
    # swinging curve); listing it keeps no section of the findings out of the table. A twin's
    # row shows its runs' cell, whose finding is listed there once.
    apart_cells = {(a, d) for a, d, _ in apart}
    others = [(a, d, group, checks[finding_key(group[0])]) for a, d, group in with_results
              if (a, d) not in apart_cells and (a, d) not in shared and finding_key(group[0]) in checks]
    lines += ["", "## Other cells checked", "",
              "Cells within both error bars of the paper, or without a paper number, whose runs were checked all the "
              f"same ({checks_file}):", ""]
    lines += [line for a, d, group, check in others
              for line in finding(f"{d}, {a}: {against_paper(a, d, group)}.", check)] or ["- none"]
    return "\n".join(lines) + "\n"


def figure(results: list[dict], steps: int, path: Path, algorithms: list[str] | None = None,
           datasets: list[str] | None = None) -> None:
    """One panel per dataset: each algorithm's mean curve over seeds (D4RL scale) with its
    min-max band, and the paper's score as a dashed line of the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells, columns, rows, paper, _, _ = _cells(results, steps, algorithms, datasets)
    colours = {a: plt.get_cmap("tab10")(i % 10) for i, a in enumerate(columns)}
    ncols = min(3, len(rows))
    nrows = math.ceil(len(rows) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 2.9 * nrows), squeeze=False)
    for ax, dataset in zip(axes.flat, rows):
        for algorithm in columns:
            group = cells.get((algorithm, dataset))
            if group:
                curves = [[row["d4rl_normalized_score"] for row in r["evaluations"]] for r in group]
                x = [row["step"] for row in group[0]["evaluations"]]
                if all(len(c) == len(x) for c in curves):
                    scores = np.array(curves)
                    ax.plot(x, scores.mean(0), marker="o", ms=3, color=colours[algorithm],
                            label=f"{algorithm} (n={len(group)})")
                    ax.fill_between(x, scores.min(0), scores.max(0), color=colours[algorithm], alpha=0.2)
            if (algorithm, dataset) in paper:
                ax.axhline(paper[(algorithm, dataset)][0], color=colours[algorithm], ls="--", lw=1)
        if not any(cells.get((a, dataset)) for a in columns):
            ax.text(0.5, 0.5, "no results", ha="center", va="center", transform=ax.transAxes, color="grey")
        ax.set_title(dataset, fontsize=9)
        ax.set_xlim(0, steps)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes.flat[len(rows):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colours[a], marker="o", ms=3, label=a) for a in columns]
    handles.append(plt.Line2D([], [], color="grey", ls="--", label="paper, Table 1"))
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 7), fontsize=8)
    fig.supxlabel("gradient steps", fontsize=9)
    fig.supylabel("normalized score (D4RL scale)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def cell_comparison(results_root: Path, dataset: str, steps: int = PROTOCOL_STEPS) -> list[str]:
    """Lines that set a run on ``dataset`` beside Table 1's cell: each method's final score over
    its seeds at ``steps`` (ours and D4RL's scale) from the results under ``results_root``, with
    the paper's number where it has one; the paper's numbers alone where no result is there."""
    results = load_results(results_root) if Path(results_root).is_dir() else []
    table = _cells(results, steps, None, [dataset])
    lines = []
    for column in table.columns:
        group = table.groups.get((column, dataset))
        paper = table.paper.get((column, dataset))
        if not group and not paper:
            continue
        ours = (f"{_mean_std([final_score(r, 'ours') for r in group])} (D4RL {_mean_std([final_score(r, 'd4rl') for r in group])},"
                f" n={len(group)})" if group else "no result here")
        lines.append(f"{column}: {ours}" + (" [paper: {:.2f} ± {:.2f}]".format(*paper) if paper else ""))
    return lines


def write_table(results_root: Path, out: Path, steps: int | None = None, algorithms: list[str] | None = None,
                datasets: list[str] | None = None, damaged: list[str] | None = None) -> tuple[Path, Path]:
    """``out``.md and ``out``.png from the results under ``results_root`` at ``steps`` gradient
    steps (default: the step count most results have, the protocol table's rather than its few
    extensions'; of equals, the largest). Its findings come from ``<out name>_findings.md``
    beside the results folder (``read_notes``). A result that cannot be used raises, or with
    ``damaged`` given is left out (its cell counts it as missing) and described there
    (``load_results``)."""
    results = load_results(results_root, damaged)
    if steps is None:
        if not results:
            raise FileNotFoundError(f"no results under {results_root}: run imitate-sweep run first, or give --steps")
        counts = Counter(r["steps"] for r in results)
        steps = max(counts, key=lambda s: (counts[s], s))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    md, png = out.with_name(out.name + ".md"), out.with_name(out.name + ".png")
    command = f"imitate-sweep table --steps {steps} --results {results_root} --out {out}"
    with atomic_file(md) as tmp:
        tmp.write_text(markdown(results, steps, algorithms, datasets, command,
                                read_notes(Path(results_root).parent, out.name)))
    figure(results, steps, png, algorithms, datasets)
    return md, png
