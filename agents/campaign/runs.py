"""A run of the campaign: its identity and folders (``Run``), its execution (``execute``: train,
resume, evaluate finally, the result), the restore of its checkpoint that analyses read
(``restore``, ``trained_state``, ``trained_learner``), and the twins: runs on one of a task's
datasets that stand for its others (``expert_split_twins``, ``twin_cells``, ``unfinished``,
``stand_ins``).

A run is the resumable unit: ``execute(run)`` trains with ``agents.loop.train`` in the run's
folder (``runs/sweep/<algorithm>/<dataset>/seed<k>-<steps>[-<precision>]/``: checkpoint, log,
curve), resuming from its checkpoint if there is one, then evaluates the final policy over
``final_episodes`` seeded episodes and returns the result, which the driver writes to
``results/runs/<algorithm>/<dataset>/seed<k>-<steps>[-<precision>].json`` (``results``). A run holds
its run folder's lock while it trains (``agents.checkpoint.holding``)."""
from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shutil
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import imitate_data
from agents import checkpoint as checkpoints
from agents.algorithm import Algorithm
from agents.campaign.results import (RESULTS_ROOT, RUNS_ROOT, ResultError, check_result, finished_result, key_of,
                                     read_json, result_stems, stem_of, write_json)
from agents.loop import Learner, resolved_config, scores, train
from agents.precision import native_bf16
from agents.registry import ALGORITHMS
from imitate_data import DatasetError, DatasetSizes, list_datasets, load_dataset, parse_dataset_name
from imitate_data.collect import Rollouts
from imitate_data.files import atomic_file

# The final evaluation's episodes are seeded apart from the periodic ones (10_000 + k), so that
# its 50 episodes are not the last evaluation's 10 plus 40 more.
FINAL_SEED_BASE = 20_000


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
        """The dataset's folder name (``agents.campaign.results.key_of``)."""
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


def conflict(run: Run) -> str | None:
    """Why ``run`` cannot reuse its result file or run folder (made with other settings), or None.
    A result also records the config it trained with, which must be the one the run would
    train with now: a changed default (``agents.campaign.recoil_settings.DATASET_SETTINGS``) makes the result
    another run's. (A run folder's checkpoint is checked against the config by ``train``.) A
    result that cannot be used is no conflict: it is set aside before the run (``set_aside``)."""
    for path, recorded in ((run.result_path, finished_result(run.result_path)),
                           (run.run_dir / "run.json", read_json(run.run_dir / "run.json"))):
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
    and continuing it is resuming (tests/test_agents/test_campaign/test_sweep.py checks both)."""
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
    cached = read_json(path) or {}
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


def expert_split_twins(algorithm: type[Algorithm], dataset: str, options: dict,
                       sizes: DatasetSizes = DatasetSizes()) -> list[str]:
    """The other datasets on which a run of ``algorithm`` with ``options`` trains and is evaluated
    as on ``dataset``, so that one run's result stands for the others': with its config there
    the algorithm reads the expert split only (``Algorithm.reads_offline``), the datasets' expert
    splits have one origin (``Composition.expert_split_origin``: a task's compositions, which
    share its environment and reference scores too), and the config is the same on each."""
    composition = parse_dataset_name(dataset)
    config = resolved_config(algorithm, composition, options)
    if algorithm.reads_offline(config):
        return []
    origin = composition.expert_split_origin(sizes)
    return [name for name in list_datasets() if name != composition.name
            and parse_dataset_name(name).expert_split_origin(sizes) == origin
            and resolved_config(algorithm, parse_dataset_name(name), options) == config]


def twin_cells(result: dict) -> list[str]:
    """The rows whose runs ``result``'s run stands for (``agents.campaign.runs.expert_split_twins``): a
    task's other compositions, for a run that reads the expert split only."""
    sizes = DatasetSizes(**result["sizes"]) if result.get("sizes") else DatasetSizes()
    twins = expert_split_twins(ALGORITHMS[result["algorithm"]], result["dataset"], result.get("options", {}), sizes)
    return [twin if sizes.is_canonical else f"{twin}@{sizes.namespace}" for twin in twins]


def unfinished(runs: list[Run]) -> tuple[list[Run], list[tuple[Run, Run]]]:
    """The runs left to train, and (run, twin) for the runs that need not train: a twin
    (``agents.campaign.runs.expert_split_twins``: the same run on a dataset whose data it sees alike)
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


def stand_ins(results_root: Path) -> dict[tuple[str, str, str], str]:
    """{(algorithm, dataset key, stem): the dataset key whose result stands for it} for the runs
    without a result of their own that a twin's result stands for (see ``unfinished``); the
    first twin by name where several have one."""
    done = result_stems(results_root, "*/*/*.json")
    standing: dict[tuple[str, str, str], str] = {}
    for a, d, s in sorted(done):
        result = finished_result(Path(results_root) / a / d / f"{s}.json")
        if result and a in ALGORITHMS:
            for twin in twin_cells(result):
                if (a, twin, s) not in done:
                    standing.setdefault((a, twin, s), d)
    return standing
