"""Sweeps: many (algorithm, dataset, seed) runs, each one Ray task, from one machine to a cluster.

    imitate-sweep run --algorithms recoil smodice oril rce --datasets all --seeds 0 1 2 --steps 100000
    imitate-sweep status [--steps 100000]
    imitate-sweep table [--steps 100000] [--out results/table1]

A run is the resumable unit: ``execute(run)`` trains with ``agents.loop.train`` in the run's
folder (``runs/sweep/<algorithm>/<dataset>/seed<k>-<steps>[-<precision>]/``: checkpoint, log,
curve), resuming from its checkpoint if there is one, then evaluates the final policy over
``final_episodes`` seeded episodes and returns the result. The driver writes that result to
``results/runs/<algorithm>/<dataset>/seed<k>-<steps>[-<precision>].json`` (small, meant to be
committed); a run whose result reads back as its own (``agents.table.read_result``: the schema,
finite scores, the run its path names) is skipped, and one that does not is moved aside
(``<name>.damaged``), never overwritten, and run again. A task holds its run folder's lock while it
trains (``agents.checkpoint.holding``). A task whose worker dies (killed, node lost) is retried by
Ray and resumes from the checkpoint, so its result is the one of an uninterrupted run.

Ray is an optional extra (``pip install -e ".[sweep]"``): only ``run`` needs it.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import difflib
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import imitate_data
from agents.cli import options_of
from agents import checkpoint as checkpoints
from agents.loop import Learner, expert_split_twins, make_config, native_bf16, resolved_config, scores, train
from agents.registry import ALGORITHMS
from agents.table import ResultError, check_result, key_of, read_result, stem_of, twin_cells, write_table
from imitate_data import (DatasetError, DatasetSizes, Rollouts, atomic_file, atomic_write_text, list_datasets,
                          load_dataset, parse_arguments, parse_dataset_name)

RUNS_ROOT = Path("runs") / "sweep"  # checkpoints and logs: not committed (runs/ is gitignored)
RESULTS_ROOT = Path("results") / "runs"  # one JSON per finished run: committed
# The final evaluation's episodes are seeded apart from the periodic ones (10_000 + k), so that
# its 50 episodes are not the last evaluation's 10 plus 40 more.
FINAL_SEED_BASE = 20_000
SWEEP_EXTRA = 'pip install -e ".[sweep]"'
_STEM = re.compile(r"seed(?P<seed>\d+)-(?P<steps>\d+)(?P<suffix>(-[a-z0-9]+)*)")


@dataclass
class Run:
    """One (algorithm, dataset, seed) run of a sweep: what it trains, how it is evaluated, where
    it lives. Everything but the two roots is its identity, recorded in its folder and result."""

    algorithm: str
    dataset: str
    seed: int
    steps: int
    eval_every: int = 10_000  # the Table 1 protocol: every 10k steps over 10 episodes,
    eval_episodes: int = 10
    final_episodes: int = 50  # and a final evaluation over 50 seeded episodes
    precision: str = "fp32"
    compile: bool = False
    options: dict = field(default_factory=dict)  # --set key=value, passed to the algorithm's Config
    sizes: DatasetSizes = DatasetSizes()
    runs_root: Path = RUNS_ROOT
    results_root: Path = RESULTS_ROOT

    @classmethod
    def from_folder(cls, run_dir: Path) -> Run:
        """The run whose folder (``run_dir``) holds its spec (``run.json``): its runs root is
        three levels up, ``<runs_root>/<algorithm>/<dataset_key>/<stem>``."""
        path = Path(run_dir) / "run.json"
        try:
            spec = json.loads(path.read_text())
            sizes = spec.pop("sizes")  # None: the protocol's sizes
            return cls(**spec, sizes=DatasetSizes(**sizes) if sizes else DatasetSizes(),
                       runs_root=Path(run_dir).parents[2])
        except (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError, AttributeError) as e:
            raise ValueError(f"{path} does not hold a run's spec ({type(e).__name__}: {e}): the run folder is "
                             "damaged, or not a sweep run's.") from None

    @property
    def dataset_key(self) -> str:
        """The dataset's folder name (``agents.table.key_of``)."""
        return key_of(self.dataset, self.sizes)

    @property
    def stem(self) -> str:
        return stem_of(self.seed, self.steps, self.precision, self.compile)

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_root) / self.algorithm / self.dataset_key / self.stem

    @property
    def result_path(self) -> Path:
        return Path(self.results_root) / self.algorithm / self.dataset_key / f"{self.stem}.json"

    @property
    def label(self) -> str:
        return f"{self.algorithm} {self.dataset_key} {self.stem}"

    def spec(self) -> dict:
        """The identity of the run as JSON values (what a resumed or skipped run must match)."""
        spec = {"algorithm": self.algorithm, "dataset": self.dataset, "seed": self.seed, "steps": self.steps,
                "eval_every": self.eval_every, "eval_episodes": self.eval_episodes,
                "final_episodes": self.final_episodes, "precision": self.precision, "compile": self.compile,
                "options": self.options,
                "sizes": None if self.sizes.is_canonical else dataclasses.asdict(self.sizes)}
        return json.loads(json.dumps(spec))  # tuples -> lists, as they read back from a file

    def config(self) -> dict:
        """The algorithm config the run trains with (its dataset's defaults and ``options``
        applied), as JSON values: the ``config`` of its result."""
        config = resolved_config(ALGORITHMS[self.algorithm], parse_dataset_name(self.dataset), self.options)
        return json.loads(json.dumps(dataclasses.asdict(config)))


def write_json(obj: object, path: Path) -> None:
    """``obj`` as indented JSON, written atomically (never a half-written file)."""
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def _read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None where there is none to read (a run folder's own files,
    which the run writes again)."""
    try:
        found = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return found if isinstance(found, dict) else None


def finished_result(path: Path) -> dict | None:
    """The result in ``path`` if it reads back as the run's (``read_result``); None if it is
    missing or cannot be used (``damage`` says why)."""
    try:
        return read_result(path)
    except (FileNotFoundError, ResultError):
        return None


def damage(path: Path) -> str | None:
    """Why the result file ``path`` cannot be used, or None where it can or is not there."""
    try:
        read_result(path)
    except FileNotFoundError:
        return None
    except ResultError as e:
        return str(e)
    return None


def set_aside(path: Path) -> Path:
    """Move the damaged result ``path`` out of the run's way, to ``<name>.damaged`` (``-2``, ``-3``...
    where taken): it may be all that is left of the run, so it is never overwritten."""
    for k in range(1, 1000):
        aside = path.with_name(f"{path.name}.damaged" + (f"-{k}" if k > 1 else ""))
        try:
            os.link(path, aside)  # fails where the name is taken: nothing is replaced
        except FileExistsError:
            continue
        path.unlink()
        return aside
    raise FileExistsError(f"{path}: 999 damaged copies are already beside it; move them away")


def _set_aside_damaged(runs: list[Run]) -> None:
    for run in runs:
        if (why := damage(run.result_path)) is not None:
            print(f"{why}: moved aside to {set_aside(run.result_path).name}")


def conflict(run: Run) -> str | None:
    """Why ``run`` cannot reuse its result file or run folder (made with other settings), or None.
    A result also records the config it trained with, which must be the one the run would
    train with now: a changed default (``agents.recoil.DATASET_SETTINGS``) makes the result
    another run's. (A run folder's checkpoint is checked against the config by ``train``.) A
    result that cannot be used is no conflict: it is set aside before the run (``set_aside``)."""
    for path, recorded in ((run.result_path, finished_result(run.result_path)),
                           (run.run_dir / "run.json", _read_json(run.run_dir / "run.json"))):
        if recorded is None:
            continue
        differ = [f"{k}={recorded.get(k)!r} there, {v!r} here" for k, v in run.spec().items() if recorded.get(k) != v]
        if path == run.result_path:
            config, there = run.config(), recorded.get("config") or {}
            differ += [f"config {k}={there.get(k)!r} there, {v!r} here" for k, v in config.items() if there.get(k) != v]
        if differ:
            return (f"{path} was made with other settings ({'; '.join(differ)}): move it away or pass "
                    f"other --results/--runs folders.")
    return None


def _git_commit() -> tuple[str | None, bool | None]:
    """The commit of the code that runs (None where the package is not in a git checkout, e.g. a
    cluster node with an installed wheel or no git), and whether the checkout differs from it (ignored files aside)."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10)
        if commit.returncode != 0:
            return None, None
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain"],
                                capture_output=True, text=True, timeout=10)
        return commit.stdout.strip(), bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None, None


def _report_progress(run: Run, after_step: int, stop: threading.Event, every: float = 5.0) -> None:
    """Print a line per new evaluation in the run's log.csv (Ray forwards worker output to the
    driver, prefixed with the task's name and pid): progress that works on any node."""
    import csv

    log, mtime = run.run_dir / "log.csv", None
    while not stop.wait(every):
        try:
            if log.stat().st_mtime == mtime:
                continue
            mtime = log.stat().st_mtime
            with open(log, newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError:
            continue
        for row in rows:
            if int(row["step"]) > after_step:
                after_step = int(row["step"])
                print(f"{run.label}: step {row['step']}/{run.steps}, score {float(row['normalized_score']):.1f} "
                      f"(D4RL {float(row['d4rl_normalized_score']):.1f})", flush=True)


def trained_state(run: Run, dataset, checkpoint: Path | None = None) -> dict:
    """The run's checkpoint (or ``checkpoint``, a copy of an earlier one), checked (container,
    digest, and that it was trained on ``dataset``)."""
    checkpoint = checkpoint or run.run_dir / "checkpoint.pt"
    state = checkpoints.load(checkpoint)
    checkpoints.check_dataset(checkpoint, state, dataset)
    return state


def trained_learner(run: Run, dataset, state: dict) -> Learner:
    """The learner of the run's checkpointed ``state`` (``trained_state``), rebuilt as ``train``
    builds it (the config as trained: dataset defaults and --set included; its precision) with
    the trained weights."""
    learner = Learner.build(run.algorithm, dataset, steps=run.steps, seed=run.seed, precision=state["precision"],
                            **state["config"])
    learner.algorithm.load_state_dict(state["algorithm"])
    return learner


def restore(run: Run) -> tuple[dict, Learner]:
    """The run's checked checkpoint (``trained_state``) and its learner (``trained_learner``):
    what an analysis of a finished or running run reads (``Run.from_folder`` gives the run)."""
    dataset = load_dataset(run.dataset, sizes=run.sizes)
    state = trained_state(run, dataset)
    return state, trained_learner(run, dataset, state)


def final_evaluation(run: Run, dataset, state: dict, episodes: int, seed_base: int = FINAL_SEED_BASE) -> Rollouts:
    """The policy in the run's checkpointed ``state`` (``trained_state``) over ``episodes`` seeded
    episodes, with the loop's own ``evaluate`` and the algorithm rebuilt as ``train`` builds it."""
    # deterministic actions draw no random numbers
    return trained_learner(run, dataset, state).evaluate(episodes, seed_base=seed_base)


def execute(run: Run) -> dict:
    """Train (or resume) one run to its last step, evaluate it finally, and return its result.

    The body of every sweep task, and callable in-process. Idempotent: rerun after any
    interruption it continues from the checkpoint, and the final evaluation is kept in the run
    folder once made."""
    torch.set_num_threads(1)  # one task, one core: Ray reserves num_cpus=1 per task
    start = time.perf_counter()
    problem = conflict(run)
    if problem:
        raise ValueError(problem)
    with checkpoints.holding(run.run_dir):  # before its files are written: another task of the run is refused
        result = _execute(run, start)
    try:
        return check_result(result, run.result_path)  # what the table will read back, checked as it will be
    except ResultError as e:
        raise ResultError(f"{run.label}: its result is not written, since the table could not use it ({e}); "
                          f"the run's log is {run.run_dir / 'log.csv'}") from None


def shorter_run(run: Run) -> Run | None:
    """The longest run in ``run``'s runs root that is ``run`` but for fewer steps and whose
    training is finished (its checkpoint holds its last step, checked), or None."""
    found = []
    for spec in run.run_dir.parent.glob("seed*/run.json"):
        try:
            other = Run.from_folder(spec.parent)
        except ValueError:
            continue
        if other.steps < run.steps and {**other.spec(), "steps": run.steps} == run.spec():
            found.append(other)
    for other in sorted(found, key=lambda r: r.steps, reverse=True):
        try:
            if checkpoints.load(other.run_dir / "checkpoint.pt")["step"] == other.steps:
                return other
        except (FileNotFoundError, checkpoints.CheckpointError):
            continue
    return None


def continue_shorter(run: Run) -> str | None:
    """Start ``run`` from the checkpoint of its ``shorter_run``, if there is one, and return that
    run's stem. No algorithm's trajectory depends on the run's length (recoil's schedule spans
    its fixed ``actor_decay_steps``), so a run of N steps is the first N steps of a longer one
    and continuing it is resuming (tests/test_agents/test_sweep.py checks both)."""
    shorter = shorter_run(run)
    if shorter is None:
        return None
    with atomic_file(run.run_dir / "checkpoint.pt", "a continued run's checkpoint") as copy:
        shutil.copyfile(shorter.run_dir / "checkpoint.pt", copy)
    print(f"{run.label}: continuing {shorter.label} from its step {shorter.steps}", flush=True)
    return shorter.stem


def _cached_rollouts(path: Path, episodes: int) -> Rollouts | None:
    """The final evaluation kept in ``path``, if it holds ``episodes`` returns (and as many
    success flags, or none)."""
    cached = _read_json(path) or {}
    returns, successes = cached.get("returns"), cached.get("successes")
    if (cached.get("episodes") == episodes and isinstance(returns, list) and len(returns) == episodes
            and all(isinstance(r, (int, float)) and not isinstance(r, bool) for r in returns)
            and (successes is None or isinstance(successes, list) and len(successes) == episodes
                 and all(isinstance(f, bool) for f in successes))):
        return Rollouts(np.array(returns, dtype=float), None if successes is None else np.array(successes))
    return None


def successes_of(rollouts: Rollouts) -> dict:
    """The episodes' success flags as a result records them (nothing where the task has none)."""
    return {} if rollouts.successes is None else {"successes": rollouts.successes.tolist()}


def _execute(run: Run, start: float) -> dict:
    run.run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run.spec(), run.run_dir / "run.json")
    write_json({"host": socket.gethostname(), "pid": os.getpid(),
                "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")},
               run.run_dir / "worker.json")  # who holds the run now: `status` shows it
    checkpoint = run.run_dir / "checkpoint.pt"
    continued = None if checkpoint.exists() else continue_shorter(run)
    resumed_from = checkpoints.load(checkpoint)["step"] if checkpoint.exists() else 0
    print(f"{run.label}: {'resuming at step ' + str(resumed_from) if resumed_from else 'starting'} "
          f"(pid {os.getpid()} on {socket.gethostname()})", flush=True)
    try:
        dataset = load_dataset(run.dataset, sizes=run.sizes, build=False, progress=False)
    except DatasetError:
        print(f"{run.label}: building {run.dataset} on {socket.gethostname()} (imitate-data build "
              f"beforehand avoids this)", flush=True)
        dataset = load_dataset(run.dataset, sizes=run.sizes, progress=False)

    stop = threading.Event()
    reporter = threading.Thread(target=_report_progress, args=(run, resumed_from, stop), daemon=True)
    reporter.start()
    try:
        history = train(run.algorithm, dataset, steps=run.steps, seed=run.seed, eval_every=run.eval_every,
                        eval_episodes=run.eval_episodes, out_dir=run.run_dir, resume=checkpoint.exists(),
                        progress=False, precision=run.precision, compile=run.compile, **run.options)
    finally:
        stop.set()
        reporter.join()

    state = trained_state(run, dataset)
    final = None
    if run.final_episodes:
        rollouts = _cached_rollouts(run.run_dir / "final.json", run.final_episodes)
        if rollouts is None:
            rollouts = final_evaluation(run, dataset, state, run.final_episodes)
            write_json({"episodes": run.final_episodes, "returns": rollouts.returns.tolist(),
                        **successes_of(rollouts)}, run.run_dir / "final.json")
        final = {"episodes": run.final_episodes, "seed_base": FINAL_SEED_BASE, **scores(dataset, rollouts),
                 "returns": rollouts.returns.tolist(), **successes_of(rollouts)}
    commit, dirty = _git_commit()
    last = history[-1]
    return {**run.spec(), "dataset_key": run.dataset_key,
            # the config the run trained with: the algorithm's dataset defaults and --set applied
            "config": state["config"],
            "last_evaluation": {k: last[k] for k in ("step", "normalized_score", "d4rl_normalized_score")},
            "final_evaluation": final,
            "evaluations": history,
            "reference_scores": {"ours": [dataset.ref_min_score, dataset.ref_max_score],
                                 "d4rl": [dataset.metadata["d4rl_ref_min_score"],
                                          dataset.metadata["d4rl_ref_max_score"]]},
            "wall_time_s": round(time.perf_counter() - start, 2),  # of the attempt that finished it
            "resumed_from_step": resumed_from,
            "continued_from": continued,  # the stem of the shorter run whose checkpoint it started from
            "host": socket.gethostname(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            # bf16 products in hardware kernels or emulated (agents.bf16), on the host that finished it
            **({"bf16_products": "native" if native_bf16() else "emulated"} if run.precision == "bf16" else {}),
            "package_version": imitate_data.__version__,
            "torch_version": torch.__version__, "git_commit": commit, "git_dirty": dirty,
            "finished": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def unfinished(runs: list[Run]) -> tuple[list[Run], list[tuple[Run, Run]]]:
    """The runs left to train, and (run, twin) for the runs that need not train: a twin
    (``agents.loop.expert_split_twins``: the same run on a dataset whose data it sees alike)
    has a result with its settings, or comes before it in ``runs``. The table shows a twin's
    runs in the rows of the runs it stands for."""
    todo, twinned = [], []
    for run in runs:
        if finished_result(run.result_path) is not None:
            continue
        twins = [dataclasses.replace(run, dataset=dataset)
                 for dataset in expert_split_twins(ALGORITHMS[run.algorithm], run.dataset, run.options, run.sizes)]
        twin = (next((t for t in twins if finished_result(t.result_path) is not None and conflict(t) is None), None)
                or next((t for t in todo if t in twins), None))
        if twin is None:
            todo.append(run)
        else:
            twinned.append((run, twin))
    return todo, twinned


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


def _import_ray():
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
    from imitate_data import progress_bar

    ray = _import_ray()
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


# -- status --------------------------------------------------------------------------------

def _stems(root: Path, depth_glob: str) -> set[tuple[str, str, str]]:
    found = set()
    for path in Path(root).glob(depth_glob):
        algorithm, dataset, stem = path.parts[-3], path.parts[-2], path.name.removesuffix(".json")
        if _STEM.fullmatch(stem):  # not temporary files nor other folders
            found.add((algorithm, dataset, stem))
    return found


def stand_ins(results_root: Path) -> dict[tuple[str, str, str], str]:
    """{(algorithm, dataset key, stem): the dataset key whose result stands for it} for the runs
    without a result of their own that a twin's result stands for (see ``unfinished``); the
    first twin by name where several have one."""
    done = _stems(results_root, "*/*/*.json")
    standing: dict[tuple[str, str, str], str] = {}
    for a, d, s in sorted(done):
        result = finished_result(Path(results_root) / a / d / f"{s}.json")
        if result and a in ALGORITHMS:
            for twin in twin_cells(result):
                if (a, twin, s) not in done:
                    standing.setdefault((a, twin, s), d)
    return standing


def run_states(results_root: Path, runs_root: Path, algorithms: list[str] | None = None,
               datasets: list[str] | None = None, stems: list[str] | None = None,
               standing: dict[tuple[str, str, str], str] | None = None) -> list[tuple[str, str, str, str]]:
    """(state, algorithm, dataset key, stem) over the grid: done (a result), damaged (a result file
    that cannot be used, ``damage``: unfinished, set aside by the next ``run``), twin (no result of
    its own: a twin's result stands for it, ``stand_ins``, given or read here), running (a
    checkpoint but no result: in progress, or interrupted and resumed by the next ``run``) or
    missing. An axis left None is filled with what exists on disk (datasets: the twelve as well)."""
    files = _stems(results_root, "*/*/*.json")
    damaged = {key for key in files if damage(Path(results_root) / key[0] / key[1] / f"{key[2]}.json")}
    done = files - damaged
    twinned = stand_ins(results_root) if standing is None else standing
    started = {(a, d, s) for a, d, s in _stems(runs_root, "*/*/*") if (Path(runs_root) / a / d / s / "checkpoint.pt").exists()}
    found = files | started
    algorithms = algorithms or sorted({a for a, _, _ in found})
    datasets = datasets or list_datasets() + sorted({d for _, d, _ in found} - set(list_datasets()))
    order = lambda s: (int(_STEM.fullmatch(s)["steps"]), s.partition("-")[2], int(_STEM.fullmatch(s)["seed"]))
    stems = stems or sorted({s for _, _, s in found}, key=order)
    states = []
    for algorithm in algorithms:
        for dataset in datasets:
            for stem in stems:
                key = (algorithm, dataset, stem)
                states.append(("done" if key in done else "damaged" if key in damaged else "twin" if key in twinned
                               else "running" if key in started else "missing", *key))
    return states


def _status_line(state: str, algorithm: str, dataset: str, stem: str, results_root: Path, runs_root: Path,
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
        worker = _read_json(folder / "worker.json") or {}
        steps = _STEM.fullmatch(stem)["steps"]
        line += f"  evaluated at step {log[-1].split(',')[0] if len(log) > 1 else 0}/{steps}"
        if worker:
            line += f" (last started by pid {worker.get('pid')} on {worker.get('host')})"
    return line


# -- command line ------------------------------------------------------------------------------

def _choose(given: list[str], universe: list[str], what: str, known: list[str] | None = None) -> list[str]:
    """``given`` checked against ``known`` (default ``universe``); ``["all"]``: the ``universe``."""
    if given == ["all"]:
        return list(universe)
    known = known or universe
    for name in given:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=3, cutoff=0.4)
            raise ValueError(f"unknown {what} {name!r}" + (f"; did you mean {', '.join(close)}?" if close else "")
                             + f" ({what}s: all, {', '.join(known)})")
    return list(dict.fromkeys(given))


def plan(algorithms: list[str], datasets: list[str], seeds: list[int], steps: int, **settings) -> list[Run]:
    """The runs of a sweep (``settings``: the other fields of ``Run``), checked before anything
    starts: names, --set options, protocol."""
    algorithms = _choose(algorithms, list(ALGORITHMS), "algorithm")
    # "all" stays Table 1's twelve; a goal-conditioned dataset runs when named.
    datasets = _choose(datasets, list_datasets(), "dataset", list_datasets("all"))
    first = Run(algorithms[0], datasets[0], seeds[0], steps, **settings)
    for name in algorithms:
        make_config(ALGORITHMS[name], first.options)  # an unknown --set option fails here, once
    if first.steps <= 0 or first.eval_every <= 0 or first.eval_episodes < 0 or first.final_episodes < 0:
        raise ValueError("--steps and --eval-every must be > 0, --eval-episodes and --final-episodes >= 0")
    if first.precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be fp32 or bf16, got {first.precision!r}")
    return [dataclasses.replace(first, algorithm=a, dataset=d, seed=seed)
            for a in algorithms for d in datasets for seed in dict.fromkeys(seeds)]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="imitate-sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    def folders(p):
        p.add_argument("--results", type=Path, default=RESULTS_ROOT, help=f"result JSON files (default {RESULTS_ROOT})")
        p.add_argument("--runs", type=Path, default=RUNS_ROOT,
                       help=f"checkpoints and logs (default {RUNS_ROOT}; on a cluster, a shared folder lets a "
                            f"retried task resume on another node)")

    run = commands.add_parser("run", help="run every unfinished (algorithm, dataset, seed) as a Ray task")
    run.add_argument("--algorithms", nargs="+", required=True, help="names of agents.ALGORITHMS, or all")
    run.add_argument("--datasets", nargs="+", default=["all"], help="dataset names, or all (default)")
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument("--steps", type=int, required=True)
    run.add_argument("--eval-every", type=int, default=10_000)
    run.add_argument("--eval-episodes", type=int, default=10)
    run.add_argument("--final-episodes", type=int, default=50,
                     help="seeded episodes of the final evaluation after the last step (0: none)")
    run.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    run.add_argument("--compile", action="store_true", help="train(compile=True): the algorithms' compiled losses")
    run.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE",
                     help="algorithm option for every algorithm of the sweep, e.g. --set batch_size=512")
    run.add_argument("--sizes", default=None, help="a non-canonical dataset variant (see imitate-data)")
    run.add_argument("--address", default=None,
                     help="join a Ray cluster: auto (a `ray start` node of this machine) or ray://HEAD:10001; "
                          "default: start Ray here on every core")
    run.add_argument("--connect-timeout", type=float, default=60.0,
                     help="seconds to wait for the cluster at --address to answer (default 60)")
    run.add_argument("--max-retries", type=int, default=3, help="Ray retries of a task whose worker died")
    folders(run)

    status = commands.add_parser("status", help="done / running / missing runs")
    status.add_argument("--algorithms", nargs="+", default=None, help="default: those found")
    status.add_argument("--datasets", nargs="+", default=None, help="default: the twelve and any found")
    status.add_argument("--seeds", nargs="+", type=int, default=None, help="default: those found")
    status.add_argument("--steps", type=int, default=None, help="default: those found")
    status.add_argument("--precision", default="fp32", choices=["fp32", "bf16"], help="with --steps")
    status.add_argument("--sizes", default=None, help="a non-canonical dataset variant")
    folders(status)

    table = commands.add_parser("table", help="Markdown table and figure of the results, the paper's beside")
    table.add_argument("--steps", type=int, default=None,
                       help="default: the step count most results have (of equals, the largest)")
    table.add_argument("--algorithms", nargs="+", default=None, help="default: those found and the paper's")
    table.add_argument("--datasets", nargs="+", default=None, help="default: the twelve and any found")
    table.add_argument("--results", type=Path, default=RESULTS_ROOT)
    table.add_argument("--out", type=Path, default=Path("results") / "table1",
                       help="writes OUT.md and OUT.png (default results/table1)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(_parser(), argv)
    try:
        if args.command == "run":
            _import_ray()  # before anything else: one line naming the extra
            if not (args.connect_timeout > 0 and math.isfinite(args.connect_timeout)):
                raise ValueError(f"--connect-timeout must be a positive number of seconds, got {args.connect_timeout}")
            runs = plan(args.algorithms, args.datasets, args.seeds, args.steps, eval_every=args.eval_every,
                        eval_episodes=args.eval_episodes, final_episodes=args.final_episodes,
                        precision=args.precision, compile=args.compile, options=options_of(args.options),
                        sizes=DatasetSizes.parse(args.sizes), runs_root=args.runs.resolve(),
                        results_root=args.results.resolve())
            try:
                _, failed = run_sweep(runs, address=args.address, max_retries=args.max_retries,
                                      connect_timeout=args.connect_timeout)
            except KeyboardInterrupt:
                print("\nimitate-sweep: interrupted; the same command resumes every unfinished run", file=sys.stderr)
                return 130
            for run, error in failed:
                print(f"imitate-sweep: {run.label} failed: {error}", file=sys.stderr)
            return 1 if failed else 0
        if args.command == "status":
            sizes = DatasetSizes.parse(args.sizes)
            datasets = args.datasets and [d if sizes.is_canonical else f"{d}@{sizes.namespace}" for d in args.datasets]
            stems = None
            if args.seeds is not None and args.steps is not None:
                stems = [Run("", "", seed, args.steps, precision=args.precision).stem for seed in args.seeds]
            elif args.seeds is not None or args.steps is not None:
                raise ValueError("status: give --seeds and --steps together (or neither: what exists)")
            elif args.precision != "fp32":
                raise ValueError("status: --precision names the runs of --seeds and --steps; give them with it")
            standing = stand_ins(args.results)
            states = run_states(args.results, args.runs, args.algorithms, datasets, stems, standing)
            if not states:
                print(f"no runs found under {args.results} or {args.runs}")
                return 0
            for state in states:
                print(_status_line(*state, args.results, args.runs, standing))
            counts = {s: sum(1 for st in states if st[0] == s) for s in ("done", "damaged", "twin", "running", "missing")}
            print(", ".join(f"{n} {s}" for s, n in counts.items() if n or s not in ("twin", "damaged")))
            return 0
        damaged: list[str] = []
        md, png = write_table(args.results, args.out, steps=args.steps, algorithms=args.algorithms,
                              datasets=args.datasets, damaged=damaged)
        print(md.read_text())
        print(f"written {md} and {png}")
        for why in damaged:
            print(f"imitate-sweep: left out of the table as unfinished: {why}", file=sys.stderr)
        if damaged:
            print("imitate-sweep: `imitate-sweep run` with those runs' options moves each aside and runs it again",
                  file=sys.stderr)
        return 1 if damaged else 0
    except (ValueError, ImportError, DatasetError, FileNotFoundError, ConnectionError) as e:
        print(f"imitate-sweep: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
