"""The one training loop of every algorithm: batches, evaluation, logs, checkpoints, resume.

``train(name, dataset, steps=..., seed=...)`` samples the batches the algorithm asks for,
calls its ``update``, and every ``eval_every`` steps evaluates deterministic actions on
``dataset.make_env()`` over ``eval_episodes`` seeded episodes. With ``out_dir`` it writes
``log.csv``, ``curve.png`` and ``checkpoint.pt`` (everything: networks, optimisers, RNG states,
history) at every evaluation; ``resume=True`` continues from it and reproduces the curve of
an uninterrupted run exactly.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import difflib
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
from imitate_data import progress_bar

from agents import checkpoint as checkpoints
from agents.algorithm import Algorithm
from agents.bf16 import emulated_bf16_gemms
from agents.compile import compile_losses
from agents.data import TrainingData, prepare
from agents.options import check_options, check_run_arguments, sizing_options
from agents.registry import ALGORITHMS
from imitate_data import (Composition, DatasetSizes, ImitationDataset, Rollouts, atomic_file, atomic_torch_save,
                          available_memory, format_bytes, list_datasets, parse_dataset_name, roll_out)

EVAL_SEED_BASE = 10_000


PRECISIONS = ("fp32", "bf16", "auto")


def native_bf16(device: str = "cpu") -> bool:
    """Whether ``device`` runs bf16 matmuls in hardware kernels: on a CPU, oneDNN's bf16 path
    (AVX-512 or AMX). Without it, bf16 updates run with emulated products (``agents.bf16``)."""
    kind = device.split(":")[0]
    if kind == "cuda":
        return torch.cuda.is_bf16_supported()
    return kind == "cpu" and torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``precision`` itself, or for ``"auto"`` bf16 where ``device`` has native bf16, else fp32
    (emulated bf16 costs a little more than fp32: ``benchmarks/bench_precision.py``)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def update_precision(device: str, precision: str) -> contextlib.AbstractContextManager:
    """The context of one update: bf16 autocast for ``precision="bf16"``, without autocast's
    weight-cast cache. An update steps a network and may use it again (ReCOIL's V after its
    step), and the cache would serve the pre-step bf16 weights until the region ends. Compiled
    losses cast inside their graphs, so their results are the same either way. On a CPU without
    native bf16 the products inside are emulated (``agents.bf16``): autocast's reference kernels
    there took 14-19x fp32's time."""
    if precision != "bf16":
        return contextlib.nullcontext()
    kind = device.split(":")[0]
    autocast = torch.autocast(kind, dtype=torch.bfloat16, cache_enabled=False)
    if kind != "cpu" or native_bf16(device):
        return autocast
    return _Both(emulated_bf16_gemms(), autocast)


class _Both:
    """Two reusable contexts entered as one, reusable too (a generator context is not)."""

    def __init__(self, outer: contextlib.AbstractContextManager, inner: contextlib.AbstractContextManager):
        self.outer, self.inner = outer, inner

    def __enter__(self) -> None:
        self.outer.__enter__()
        try:
            self.inner.__enter__()
        except BaseException:
            self.outer.__exit__(None, None, None)
            raise

    def __exit__(self, *exc) -> None:
        try:
            self.inner.__exit__(*exc)
        finally:
            self.outer.__exit__(*exc)


def resolved_config(algorithm: type[Algorithm], composition: Composition, options: dict) -> object:
    """The config a run of ``algorithm`` on ``composition``'s dataset trains with: the dataclass
    defaults, then the algorithm's defaults for that dataset, then the user's ``options``."""
    return make_config(algorithm, {**algorithm.dataset_defaults(composition.task, composition.name), **options})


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


def make_config(algorithm: type[Algorithm], options: dict) -> object:
    """``algorithm.Config(**options)`` after checking each option's name, type (from the
    annotations) and range (declared next to the field; see ``agents.options``)."""
    return algorithm.Config(**check_options(algorithm.Config, options, algorithm.name))


def algorithm_class(name: str) -> type[Algorithm]:
    """The algorithm registered as ``name``, or an error that lists the close names."""
    if name not in ALGORITHMS:
        close = difflib.get_close_matches(name, ALGORITHMS, n=3, cutoff=0.4)
        raise ValueError(f"Unknown algorithm {name!r}"
                         + (f"; did you mean {', '.join(close)}?" if close else "")
                         + f" Algorithms: {', '.join(ALGORITHMS)}.")
    return ALGORITHMS[name]


def policy_action(algorithm: Algorithm) -> Callable[[np.ndarray], np.ndarray]:
    """The action ``algorithm`` takes in an environment: deterministic, clipped to the action box."""
    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        return np.clip(algorithm.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy(), -1.0, 1.0)

    return act


def evaluate(algorithm: Algorithm, data: TrainingData, dataset: ImitationDataset, episodes: int,
             seed_base: int = EVAL_SEED_BASE) -> Rollouts:
    """Deterministic actions over ``episodes`` seeded episodes: returns (and successes, on a
    goal-conditioned task)."""
    with data.wrap_env(dataset.make_env()) as env:
        return roll_out(env, policy_action(algorithm), episodes, seed_base)


def scores(dataset: ImitationDataset, rollouts: Rollouts) -> dict[str, float]:
    """An evaluation's numbers: the returns' mean and std, both normalized scores of the mean,
    and the success rate where the task reports one."""
    mean = rollouts.returns.mean()
    row = {"return_mean": float(mean), "return_std": float(rollouts.returns.std()),
           "normalized_score": float(dataset.normalize_score(mean)),
           "d4rl_normalized_score": float(dataset.d4rl_normalize_score(mean))}
    return row if rollouts.success_rate is None else {**row, "success_rate": rollouts.success_rate}


class OutOfMemory(ValueError):
    """An algorithm asked for more memory than its device has, at options their ranges allow: the
    error names the options that size it and the memory asked."""


# How torch's allocators say how much they could not have: the CPU's in bytes, CUDA's and MPS's in units.
_ASKED = re.compile(r"tried to allocate ([\d.]+) ?(bytes|B|KiB|MiB|GiB|TiB|PiB)\b", re.IGNORECASE)
_UNITS = {"bytes": 1, "b": 1, "kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40, "pib": 1 << 50}


@contextlib.contextmanager
def memory_named(name: str, config: object, device: str, what: str) -> Iterator[None]:
    """Turn an allocation that failed inside the block (``what`` it was doing) into an
    ``OutOfMemory`` naming the options that size it (``options.sizing_options``) and the memory
    asked; any other error passes as it is."""
    try:
        yield
    except RuntimeError as e:  # torch.OutOfMemoryError (CUDA) is one; the CPU allocator raises a plain one
        text = str(e)
        if not (isinstance(e, torch.OutOfMemoryError) or "can't allocate memory" in text or "out of memory" in text):
            raise
        found = _ASKED.search(text)
        asked = f"{format_bytes(float(found[1]) * _UNITS[found[2].lower()])} at once" if found else "more memory"
        if device.split(":")[0] == "cuda":
            has = f"{format_bytes(torch.cuda.mem_get_info(torch.device(device))[1])} on {device}"
        else:
            free = available_memory()
            has = f"{format_bytes(free)} available here" if free is not None else "the memory here"
        options = ", ".join(f"{k}={v}" for k, v in sizing_options(config).items())
        raise OutOfMemory(f"{name}: {what} asked for {asked}, more than fits ({has}). The options that size it: "
                          f"{options}; lower them (e.g. --set batch_size=...), or train where there is more "
                          "memory.") from None


@dataclasses.dataclass
class Learner:
    """Algorithm ``name`` on ``dataset`` as ``train`` builds and steps it: the config (the task's
    defaults, then the options), the data under the algorithm's transforms, the networks drawn
    from ``seed`` and the batch generator; ``update`` is the loop's update. Benchmarks and
    analyses build their algorithms through it, so what they time or read is what a run trains."""

    name: str
    dataset: ImitationDataset
    config: object
    data: TrainingData
    algorithm: Algorithm
    generator: torch.Generator
    seed: int
    steps: int  # the run's length, which the algorithm's schedules span
    device: str
    precision: str
    autocast: contextlib.AbstractContextManager = dataclasses.field(init=False)  # each update runs in it

    def __post_init__(self) -> None:
        self.autocast = update_precision(self.device, self.precision)

    @classmethod
    def build(cls, name: str, dataset: ImitationDataset, *, steps: int, seed: int = 0, device: str = "cpu",
              precision: str = "fp32", **options) -> Learner:
        algorithm_cls = algorithm_class(name)
        config = resolved_config(algorithm_cls, dataset.composition, options)
        torch.manual_seed(seed)
        data = prepare(dataset, getattr(config, "standardize", False), getattr(config, "absorbing", False), device)
        with memory_named(name, config, device, "building its networks"):
            algorithm = algorithm_cls(data.obs_dim, data.act_dim, config, steps)
        return cls(name, dataset, config, data, algorithm, torch.Generator(device=device).manual_seed(seed), seed,
                   steps, device, precision)

    def twin(self, **changes) -> Learner:
        """Another learner on the same prepared data, its networks and generator drawn again from
        the seed (the same initial state), with ``changes`` to its fields (``precision="fp32"``):
        what a benchmark compares side by side."""
        torch.manual_seed(self.seed)
        algorithm = type(self.algorithm)(self.data.obs_dim, self.data.act_dim, self.config, self.steps)
        return dataclasses.replace(self, algorithm=algorithm,
                                   generator=torch.Generator(device=self.device).manual_seed(self.seed), **changes)

    def compile(self) -> None:
        """As ``train(compile=True)``: see ``agents.compile.compile_losses``."""
        compile_losses(self.algorithm)

    def update(self, count: int = 1, **update_options) -> dict[str, torch.Tensor]:
        """``count`` updates on fresh batches; the last one's logs."""
        logs: dict[str, torch.Tensor] = {}
        with memory_named(self.name, self.config, self.device, "an update"):
            for _ in range(count):
                batch = self.data.sample(self.algorithm.batch_sizes, self.generator, self.algorithm.batch_keys)
                with self.autocast:
                    logs = self.algorithm.update(batch, **update_options)
        return logs

    def evaluate(self, episodes: int, seed_base: int = EVAL_SEED_BASE) -> Rollouts:
        return evaluate(self.algorithm, self.data, self.dataset, episodes, seed_base)


def _plot(history: list[dict], path: Path, title: str, diagnostics: tuple[str, ...] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if diagnostics else 1, figsize=(10 if diagnostics else 5, 3.2), squeeze=False)
    steps = [row["step"] for row in history]
    ax = axes[0, 0]
    ax.plot(steps, [row["normalized_score"] for row in history], marker="o")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("normalized score")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if diagnostics:  # last update's values at each evaluation; symlog: Q near 200, weights near 0
        ax = axes[0, 1]
        for key in diagnostics:
            ax.plot(steps, [row[key] for row in history], marker=".", label=key)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("gradient steps")
        ax.set_title("value diagnostics (last batch)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def _write_log(history: list[dict], path: Path) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, list(history[0]))
        writer.writeheader()
        writer.writerows(history)


class TensorBoardLog:
    """Every scalar of the history's rows as TensorBoard events in ``<run>/tensorboard/``: tags
    ``eval/`` (returns, scores), ``diagnostics/`` (the algorithm's value diagnostics) and
    ``train/`` (losses and the rest of the last update's logs), at the row's step."""

    FOLDER = "tensorboard"
    EVAL_KEYS = ("return_mean", "return_std", "normalized_score", "d4rl_normalized_score")

    @staticmethod
    def writer_class() -> type:
        """torch's ``SummaryWriter``, or one line naming the extra that installs TensorBoard."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as e:
            raise ImportError(f"log='tensorboard' needs tensorboard, which is not installed ({e}): pip install "
                              "'imitate-data[tensorboard]'.") from None
        return SummaryWriter

    def __init__(self, out: Path, diagnostics: tuple[str, ...], resume_step: int | None):
        # A resumed run hides what a killed one wrote after its checkpoint (its rows are written again).
        purge = None if resume_step is None else resume_step + 1
        self.writer = self.writer_class()(log_dir=str(out / self.FOLDER), purge_step=purge)
        self.diagnostics = diagnostics

    def tag(self, key: str) -> str:
        group = "eval" if key in self.EVAL_KEYS else "diagnostics" if key in self.diagnostics else "train"
        return f"{group}/{key}"

    def write(self, row: dict) -> None:
        for key, value in row.items():
            if key != "step":
                self.writer.add_scalar(self.tag(key), value, row["step"])
        self.writer.flush()  # readable at once, and nothing of an evaluation is lost to a kill after it

    def close(self) -> None:
        self.writer.close()


LOGS = ("csv", "tensorboard")


def train(name: str, dataset: ImitationDataset, *, steps: int, seed: int = 0, eval_every: int = 5000,
          eval_episodes: int = 10, out_dir: str | Path | None = None, resume: bool = False,
          progress: bool = True, device: str = "cpu", precision: str = "fp32", compile: bool = False,
          overwrite: bool = False, log: str = "csv", **options) -> list[dict]:
    """Train algorithm ``name`` on ``dataset`` (an ``ImitationDataset``); returns the history
    (one row per evaluation: step, return mean/std, normalized scores, last losses).

    ``precision="bf16"`` runs the updates' matmuls under bf16 autocast (AMX on recent x86
    CPUs; see benchmarks/bench_agents.py); network outputs and losses stay float32. On a CPU
    without native bf16 the products are emulated (``agents.bf16``), at a little more than
    fp32's cost: ``"auto"`` takes bf16 only where ``native_bf16(device)``, and the checkpoint
    records the precision it took. ``compile=True``
    runs the algorithm's ``compiled`` loss methods through torch.compile and its ``fused`` ones
    with their gradient as one graph (a few seconds of compilation first; the results match
    eager ones up to float rounding, so a run resumes only with the setting it started with).

    A checkpoint resumes only on the dataset (name, sizes, content) and options it was saved
    with, and only if its hash matches; ``out_dir`` holding an earlier run is refused unless
    ``resume`` or ``overwrite`` (see ``agents.checkpoint``).

    ``log="tensorboard"`` also writes every logged scalar as TensorBoard events in
    ``<out_dir>/tensorboard/`` (extra ``tensorboard``); ``log.csv`` and ``curve.png`` are written
    either way."""
    algorithm_class(name)
    precision = resolve_precision(precision, device)
    check_run_arguments(steps=steps, seed=seed, eval_every=eval_every, eval_episodes=eval_episodes)
    if log not in LOGS:
        raise ValueError(f"log must be one of {', '.join(map(repr, LOGS))}, got {log!r}")
    if log == "tensorboard" and out_dir is None:
        raise ValueError("log='tensorboard' writes into the run folder: pass out_dir (imitate-train --out).")
    if log == "tensorboard":
        TensorBoardLog.writer_class()  # a missing library fails before anything is written
    out = Path(out_dir) if out_dir is not None else None
    # Held from before anything is read or written there to the last checkpoint: a second run
    # into the folder is refused at once, not mixed with this one.
    with checkpoints.holding(out) if out is not None else contextlib.nullcontext():
        learner = Learner.build(name, dataset, steps=steps, seed=seed, device=device, precision=precision, **options)
        algorithm, cfg = learner.algorithm, learner.config
        history: list[dict] = []
        step = 0
        checkpoint = out / "checkpoint.pt" if out else None
        if out is not None:
            checkpoints.prepare_out(out, resume, overwrite)
        if resume:
            if checkpoint is None:
                raise FileNotFoundError(f"resume=True but there is no checkpoint at {checkpoint}")
            state = checkpoints.load(checkpoint, device)
            checkpoints.check_dataset(checkpoint, state, dataset)
            if (state["name"], state["config"], state["seed"], state["precision"], state["compile"]) != (
                    name, dataclasses.asdict(cfg), seed, precision, compile):
                raise ValueError(f"{checkpoint} is from another run ({state['name']}, seed {state['seed']}, "
                                 f"{state['precision']}, compile={state['compile']}, {state['config']}); "
                                 f"not resuming it with these options.")
            algorithm.load_state_dict(state["algorithm"])
            learner.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            step, history = state["step"], state["history"]
        if compile:
            learner.compile()
        board = None
        if log == "tensorboard":
            if not resume:  # events of a run killed before its first evaluation (prepare_out kept nothing else)
                shutil.rmtree(out / TensorBoardLog.FOLDER, ignore_errors=True)
            board = TensorBoardLog(out, algorithm.diagnostics, step if resume else None)

        logs: dict[str, torch.Tensor] = {}
        bar = progress_bar(total=steps, initial=step, desc=f"{name} on {dataset.name}", disable=not progress,
                   dynamic_ncols=True)
        while step < steps:
            logs = learner.update()
            step += 1
            bar.update(1)
            if step % eval_every == 0 or step == steps:
                row = {"step": step, **scores(dataset, learner.evaluate(eval_episodes)),
                       **{k: float(v) for k, v in logs.items()}}
                history.append(row)
                bar.set_postfix(score=f"{row['normalized_score']:.1f}")
                if board is not None:
                    board.write(row)
                if out is not None:
                    _write_log(history, out / "log.csv")
                    _plot(history, out / "curve.png", f"{name} on {dataset.name} (seed {seed})", algorithm.diagnostics)
                    atomic_torch_save(checkpoints.with_integrity(
                        {"name": name, "config": dataclasses.asdict(cfg), "seed": seed,
                         "precision": precision, "compile": compile, "step": step,
                         "algorithm": algorithm.state_dict(), "generator": learner.generator.get_state(),
                         "torch_rng": torch.get_rng_state(), "history": history}, dataset), checkpoint)
        bar.close()
        if board is not None:
            board.close()
        return history
