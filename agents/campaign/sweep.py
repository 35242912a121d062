"""The Ray driver of the campaign: every unfinished run (``runs.unfinished``) one Ray task, from one
machine to a cluster, each result written as it arrives; and the status grid of what is done,
running, twinned or missing (``run_states``). ``imitate-sweep`` (``cli``) drives both.

A run whose result reads back as its own (``agents.campaign.results.read_result``: the schema,
finite scores, the run its path names) is skipped, and one that does not is moved aside
(``<name>.damaged``), never overwritten, and run again. A task whose worker dies (killed, node
lost) is retried by Ray and resumes from the checkpoint, so its result is the one of an
uninterrupted run.

Ray is an optional extra (``pip install -e ".[sweep]"``): only ``run_sweep`` needs it.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

from agents.campaign.results import STEM, damage, read_json, read_result, result_stems, set_aside, write_json
from agents.campaign.runs import Run, conflict, execute, stand_ins, unfinished
from imitate_data import list_datasets

SWEEP_EXTRA = 'pip install -e ".[sweep]"'


def _set_aside_damaged(runs: list[Run]) -> None:
    for run in runs:
        if (why := damage(run.result_path)) is not None:
            print(f"{why}: moved aside to {set_aside(run.result_path).name}")


def _skipped(runs: list[Run], todo: list[Run], twinned: list[tuple[Run, Run]]) -> None:
    finished = len(runs) - len(todo) - len(twinned)
    if finished:
        print(f"{finished} of {len(runs)} runs already finished: skipped")
    for run, twin in twinned:
        print(f"{run.label}: skipped, {twin.label} stands for it (it reads the expert split only, which "
              f"{twin.dataset} shares)")


def _summary(result: dict) -> str:
    final = result["final_evaluation"] or result["last_evaluation"]
    which = f"{final['episodes']} episodes" if "episodes" in final else "last evaluation"
    return (f"score {final['normalized_score']:.1f} (D4RL {final['d4rl_normalized_score']:.1f}, {which}) "
            f"in {result['wall_time_s']:.0f} s")


def import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError(f"imitate-sweep run needs Ray: {SWEEP_EXTRA}") from None
    return ray


class ClusterUnreachable(ConnectionError):
    """No Ray cluster answered at the address given, or Ray refused to join it."""


def join_ray(ray, address: str, timeout: float):
    """``ray.init(address=address)``, given ``timeout`` seconds to answer: Ray's own wait for an
    address that does not answer is long (half a minute and more) and ends in a traceback. The
    attempt runs in a thread of its own, left behind (a daemon) if it outlasts the timeout."""
    outcome: list = []

    def attempt() -> None:
        try:
            outcome.append(ray.init(address=address))
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread as it is
            outcome.append(e)

    thread = threading.Thread(target=attempt, name="ray.init", daemon=True)
    thread.start()
    thread.join(timeout)
    start_one = ("start one with `RAY_worker_niceness=0 ray start --head` (see the README's cluster section), or "
                 "leave --address out to start Ray here on every core")
    if not outcome:
        raise ClusterUnreachable(f"no Ray cluster answered at --address {address} within {timeout:g} s "
                                 f"(--connect-timeout): check that one runs there and that its port is reachable from "
                                 f"here (Ray Client listens on 10001 of the head), or {start_one}.")
    if isinstance(outcome[0], ConnectionError):
        if address == "auto":
            raise ClusterUnreachable(f"--address auto joins a Ray cluster started on this machine, and none runs "
                                     f"here: {start_one}.") from None
        raise ClusterUnreachable(f"Ray could not join the cluster at --address {address}: {outcome[0]}") from None
    if isinstance(outcome[0], BaseException):
        raise outcome[0]
    return outcome[0]


def run_sweep(runs: list[Run], *, address: str | None = None, max_retries: int = 3, progress: bool = True,
              connect_timeout: float = 60.0) -> tuple[list[Run], list[tuple[Run, str]]]:
    """Run every unfinished run as one Ray task (``num_cpus=1``) and write each result as it
    arrives; returns (finished now, failed with their errors). Starts a local Ray on every core,
    or joins ``address`` (``auto``, ``ray://host:10001``; ``join_ray``, ``connect_timeout``
    seconds), unless Ray is already initialised."""
    from imitate_data.progress import progress_bar

    ray = import_ray()
    problems = [p for p in map(conflict, runs) if p]
    if problems:
        raise ValueError(problems[0] + (f" ({len(problems) - 1} more such runs)" if len(problems) > 1 else ""))
    todo, twinned = unfinished(runs)
    _skipped(runs, todo, twinned)
    if not todo:
        _set_aside_damaged([run for run, _ in twinned])
        return [], []
    if not ray.is_initialized():
        if address is None:
            # Ray runs its workers at nice 15, so any other process here (tests, a build) would
            # take the cores from the runs; a `ray start` node takes the variable from its shell.
            os.environ.setdefault("RAY_worker_niceness", "0")
            context = ray.init()
        else:
            context = join_ray(ray, address, connect_timeout)
        if getattr(context, "dashboard_url", None):  # only with ray[default] installed
            print(f"Ray dashboard: http://{context.dashboard_url}")
    _set_aside_damaged(todo + [run for run, _ in twinned])
    print(f"{len(todo)} runs on {int(ray.cluster_resources().get('CPU', 0))} CPUs "
          f"(results in {Path(todo[0].results_root)}, runs in {Path(todo[0].runs_root)})")
    task = ray.remote(num_cpus=1, max_retries=max_retries)(execute)
    pending = {task.options(name=run.label.replace(" ", "/")).remote(run): run for run in todo}
    finished, failed = [], []
    with progress_bar(total=len(todo), desc="runs finished", unit="run", disable=not progress, dynamic_ncols=True) as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready[0])
            try:
                result = ray.get(ready[0])
            except Exception as e:  # the run's own error, or its worker died more than max_retries times
                failed.append((run, str(e).strip().splitlines()[-1]))
                bar.write(f"FAILED {run.label}: {failed[-1][1]}")
            else:
                write_json(result, run.result_path)
                finished.append(run)
                bar.write(f"done {run.label}: {_summary(result)}")
            bar.update(1)
    return finished, failed


def run_in_process(runs: list[Run]) -> list[Run]:
    """The same runs one after another in this process, without Ray (benchmarks/bench_sweep.py's
    reference; also a way to debug one run)."""
    todo, twinned = unfinished(runs)
    _skipped(runs, todo, twinned)
    _set_aside_damaged(todo + [run for run, _ in twinned])
    for run in todo:
        write_json(execute(run), run.result_path)
    return todo


# -- status ------------------------------------------------------------------------------------

def run_states(results_root: Path, runs_root: Path, algorithms: list[str] | None = None,
               datasets: list[str] | None = None, stems: list[str] | None = None,
               standing: dict[tuple[str, str, str], str] | None = None) -> list[tuple[str, str, str, str]]:
    """(state, algorithm, dataset key, stem) over the grid: done (a result), damaged (a result file
    that cannot be used, ``damage``: unfinished, set aside by the next ``run``), twin (no result of
    its own: a twin's result stands for it, ``stand_ins``, given or read here), running (a
    checkpoint but no result: in progress, or interrupted and resumed by the next ``run``) or
    missing. An axis left None is filled with what exists on disk (datasets: the twelve as well)."""
    files = result_stems(results_root, "*/*/*.json")
    damaged = {key for key in files if damage(Path(results_root) / key[0] / key[1] / f"{key[2]}.json")}
    done = files - damaged
    twinned = stand_ins(results_root) if standing is None else standing
    started = {(a, d, s) for a, d, s in result_stems(runs_root, "*/*/*") if (Path(runs_root) / a / d / s / "checkpoint.pt").exists()}
    found = files | started
    algorithms = algorithms or sorted({a for a, _, _ in found})
    datasets = datasets or list_datasets() + sorted({d for _, d, _ in found} - set(list_datasets()))
    order = lambda s: (int(STEM.fullmatch(s)["steps"]), s.partition("-")[2], int(STEM.fullmatch(s)["seed"]))
    stems = stems or sorted({s for _, _, s in found}, key=order)
    states = []
    for algorithm in algorithms:
        for dataset in datasets:
            for stem in stems:
                key = (algorithm, dataset, stem)
                states.append(("done" if key in done else "damaged" if key in damaged else "twin" if key in twinned
                               else "running" if key in started else "missing", *key))
    return states


def status_line(state: str, algorithm: str, dataset: str, stem: str, results_root: Path, runs_root: Path,
                 standing: dict[tuple[str, str, str], str]) -> str:
    line = f"{state:8} {algorithm:16} {dataset:30} {stem}"
    if state == "done":
        line += f"  {_summary(read_result(Path(results_root) / algorithm / dataset / f'{stem}.json'))}"
    elif state == "damaged":
        line += (f"  {damage(Path(results_root) / algorithm / dataset / f'{stem}.json')}: unfinished; "
                 "`imitate-sweep run` with its options moves it aside and runs it again")
    elif state == "twin":
        line += f"  {standing[(algorithm, dataset, stem)]}'s run stands for it"
    elif state == "running":
        folder = Path(runs_root) / algorithm / dataset / stem
        log = (folder / "log.csv").read_text().strip().splitlines() if (folder / "log.csv").exists() else []
        worker = read_json(folder / "worker.json") or {}
        steps = STEM.fullmatch(stem)["steps"]
        line += f"  evaluated at step {log[-1].split(',')[0] if len(log) > 1 else 0}/{steps}"
        if worker:
            line += f" (last started by pid {worker.get('pid')} on {worker.get('host')})"
    return line
