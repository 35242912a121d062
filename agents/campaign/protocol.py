"""The Table 1 protocol: its text, its rules (the 300k extension of a cell still rising, a cell
apart from the paper, a ``recoil`` critic that diverged by the settings rule) and the paper's
numbers and the findings files that the table sets beside the results."""
from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np

from agents.campaign.recoil_settings import critic_diverged, critic_warmup
from agents.registry import ALGORITHMS

PAPER_TABLE = Path(__file__).parent.parent / "paper_table1.json"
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


def final_score(result: dict, scale: str) -> float:
    """The final evaluation's score where the run made one, else the last periodic evaluation's."""
    final = result["final_evaluation"] or result["last_evaluation"]
    return final[SCALES[scale]]


PROTOCOL = """Protocol. Methods: `recoil` (the Table 1 method, per-task settings of
`agents.campaign.recoil_settings.TASK_SETTINGS` chosen by the divergence rule from critic-only runs, never from
returns, or per dataset in `agents.campaign.recoil_settings.DATASET_SETTINGS` where its critics diverged under its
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
    """Why a ``recoil`` run's critic diverged by the settings rule (``agents.campaign.recoil_settings.critic_diverged``)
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
    config = dataclasses.asdict(ALGORITHMS["recoil"].Config()) | result.get("config", {})
    steps, q_max_abs, critic_loss = ([e[k] for e in evaluations] for k in ("step", "q_max_abs", "critic_loss"))
    for end in range(1, len(evaluations) + 1):
        reason = critic_diverged(steps[:end], q_max_abs[:end], critic_loss[:end], config["expert_q"],
                                 critic_warmup(config["gamma"], config["tau"]),
                                 growth=math.inf)
        if reason is not None:
            return reason
    return None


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
