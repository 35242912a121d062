"""The results file and figure of a table (``write_table``): the cells (``cells``) laid out as
Markdown, one section a function, and as one panel per dataset."""
from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np

from agents.campaign.cells import (Cells, best_periodic, budget, expert_level, final_success, finding_key, label,
                                   last_three, mean_std, rising_cells, table_cells)
from agents.campaign.protocol import (EXTENSION_STEPS, FINDINGS, PROTOCOL, PROTOCOL_STEPS, REFERENCE_ROWS,
                                      critic_divergence, disagrees, final_score, paper_scores, read_notes)
from agents.campaign.results import load_results
from imitate_data.files import atomic_file


def markdown(results: list[dict], steps: int, algorithms: list[str] | None = None,
             datasets: list[str] | None = None, command: str | None = None, notes: dict | None = None) -> str:
    """The results file. ``notes`` (``read_notes``): what each cell's runs show and what was
    checked, and ``reproduce/table1/run_cost.py``'s projected costs."""
    notes = notes or {}
    table = table_cells(results, steps, algorithms, datasets)
    used = [r for key, group in table.groups.items() if key not in table.shared for r in group]
    lines = _introduction(table, steps, used, command)
    lines += _final_scores(table)
    lines += _every_cell(table)
    lines += _budget(table, steps, used, notes.get("costs"))
    lines += _extensions(table)
    lines += _diverged_critics(table)
    lines += _findings(table, notes)
    return "\n".join(lines) + "\n"


def _runs_of(table: Cells, algorithm: str, dataset: str) -> str:
    """``, runs of <dataset>`` for a twin's cell, whose runs are another row's."""
    return f", runs of {table.shared[(algorithm, dataset)]}" if (algorithm, dataset) in table.shared else ""


def _introduction(table: Cells, steps: int, used: list[dict], command: str | None) -> list[str]:
    extended = table.extended
    _, source = paper_scores()
    finals = sorted({r["final_episodes"] for r in used})
    protocol = sorted({(r["eval_every"], r["eval_episodes"]) for r in used})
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
        "(`agents.campaign.runs.expert_split_twins`).", "",
        "## Final score, D4RL scale, [paper]", ""]
    return lines


def _final_scores(table: Cells) -> list[str]:
    cells, columns, rows, paper, _, extended = table

    def absent(algorithm: str, dataset: str) -> str:
        return "not extended" if extended is not None and (algorithm, dataset) not in extended else "missing"

    lines = [
        "| dataset | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for dataset in rows:
        row = []
        for algorithm in columns:
            group = cells.get((algorithm, dataset))
            text = (f"{mean_std([final_score(r, 'd4rl') for r in group])} (n={len(group)}{_runs_of(table, algorithm, dataset)})"
                    if group else absent(algorithm, dataset))
            if (algorithm, dataset) in paper:
                text += " [{:.2f} ± {:.2f}]".format(*paper[(algorithm, dataset)])
            row.append(text)
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    return lines + _success_rates(table)


def _success_rates(table: Cells) -> list[str]:
    """The final success rates of the cells whose runs report one (the goal-conditioned tasks)."""
    cells, columns, rows = table.groups, table.columns, table.rows
    with_success = [(a, d) for d in rows for a in columns
                    if cells.get((a, d)) and all(final_success(r) is not None for r in cells[(a, d)])]
    rated = [a for a in columns if any(column == a for column, _ in with_success)]
    if not with_success:
        return []
    lines = ["", "## Final success rate, % of episodes that end at the goal", "",
             "On the goal-conditioned tasks: the fraction of the final evaluation's episodes whose last step "
             "reports success, mean ± std over seeds.", "",
             "| dataset | " + " | ".join(rated) + " |", "|---" * (len(rated) + 1) + "|"]
    for dataset in dict.fromkeys(d for _, d in with_success):
        lines.append(f"| {dataset} | " + " | ".join(
            f"{mean_std([100 * final_success(r) for r in cells[(a, dataset)]])} (n={len(cells[(a, dataset)])})"
            if (a, dataset) in with_success else "missing" for a in rated) + " |")
    return lines


def _every_cell(table: Cells) -> list[str]:
    cells, columns, rows, paper, _, _ = table
    lines = ["", "## Every cell with results", "",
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
            lines.append(f"| {dataset} | {algorithm} | {len(group)}{_runs_of(table, algorithm, dataset)} | {mean_std([final_score(r, 'd4rl') for r in group])} "
                         f"| {mean_std([final_score(r, 'ours') for r in group])} | {seeds} "
                         f"| {mean_std([last_three(r, 'd4rl') for r in group])} "
                         f"| {mean_std([last_three(r, 'ours') for r in group])} "
                         f"| {mean_std([best_periodic(r, 'd4rl') for r in group])} | {expert_level(group[0]):.1f} | {p} |")
    return lines


def _budget(table: Cells, steps: int, used: list[dict], costs: dict | None) -> list[str]:
    columns, extended = table.columns, table.extended
    lines = ["", "## Budget", "",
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
    return lines


def _extensions(table: Cells) -> list[str]:
    cells, extended = table.groups, table.extended
    lines = ["", "## Extensions", ""]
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
    return lines


def _diverged_critics(table: Cells) -> list[str]:
    cells, columns, rows = table.groups, table.columns, table.rows
    diverged = [(d, r, critic_divergence(r)) for d in rows for a in columns for r in cells.get((a, d), [])]
    lines = ["", "## Critics that diverged", "",
              "Runs whose logged critic statistics (at each periodic evaluation) fail the divergence rule that "
              "chose the settings on random+expert (`agents.campaign.recoil_settings.critic_diverged`, without its growth test, "
              "which one batch's max |Q| is too noisy for): on these datasets the task's setting does not hold.", ""]
    lines += [f"- {d}, {label(r)}, seed {r['seed']}: {why}" for d, r, why in diverged if why] or ["- none"]
    return lines


def _findings(table: Cells, notes: dict) -> list[str]:
    cells, columns, rows, paper, shared, _ = table
    checks = notes.get("checks", {})
    checks_file = notes.get("checks_file", FINDINGS)
    with_results = [(a, d, cells[(a, d)]) for d in rows for a in columns if (a, d) in cells]
    apart = [(a, d, group) for a, d, group in with_results
             if (a, d) in paper and disagrees(group, paper[(a, d)])]

    def against_paper(a: str, d: str, group: list[dict]) -> str:
        ours = mean_std([final_score(r, 'd4rl') for r in group])
        return f"{ours} against " + "{:.2f} ± {:.2f}".format(*paper[(a, d)]) if (a, d) in paper else ours

    def finding(heading: str, text: str) -> list[str]:
        # the finding's own lines, indented, continue the bullet in Markdown
        return [f"- {heading}"] + [f"  {line}" if line else "" for line in text.splitlines()]

    lines = ["", "## Cells apart from the paper", "",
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
    return lines


def figure(results: list[dict], steps: int, path: Path, algorithms: list[str] | None = None,
           datasets: list[str] | None = None) -> None:
    """One panel per dataset: each algorithm's mean curve over seeds (D4RL scale) with its
    min-max band, and the paper's score as a dashed line of the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells, columns, rows, paper, _, _ = table_cells(results, steps, algorithms, datasets)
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
