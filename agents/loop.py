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
import dataclasses
import difflib
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from agents import checkpoint as checkpoints
from agents.algorithm import Algorithm
from agents.compile import compile_losses
from agents.data import TrainingData, prepare
from agents.logs import LOGS, TensorBoardLog, plot_curve, write_csv_log
from agents.options import check_options, check_run_arguments, sizing_options
from agents.precision import resolve_precision, update_precision
from agents.registry import ALGORITHMS
from imitate_data import Composition, ImitationDataset
from imitate_data.collect import Rollouts, roll_out
from imitate_data.files import atomic_torch_save, available_memory, format_bytes
from imitate_data.progress import progress_bar

EVAL_SEED_BASE = 10_000


def resolved_config(algorithm: type[Algorithm], composition: Composition, options: dict) -> object:
    """The config a run of ``algorithm`` on ``composition``'s dataset trains with: the dataclass
    defaults, then the algorithm's defaults for that dataset, then the user's ``options``."""
    return make_config(algorithm, {**algorithm.dataset_defaults(composition.task, composition.name), **options})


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
    out = Path(out_dir) if out_dir is not None else None
    precision = _check_train_arguments(name, out, precision, device, log=log, steps=steps, seed=seed,
                                       eval_every=eval_every, eval_episodes=eval_episodes)
    # Held from before anything is read or written there to the last checkpoint: a second run
    # into the folder is refused at once, not mixed with this one.
    with checkpoints.holding(out) if out is not None else contextlib.nullcontext():
        learner = Learner.build(name, dataset, steps=steps, seed=seed, device=device, precision=precision, **options)
        checkpoint = out / "checkpoint.pt" if out else None
        if out is not None:
            checkpoints.prepare_out(out, resume, overwrite)
        step, history = _resume(learner, checkpoint, compile) if resume else (0, [])
        if compile:
            learner.compile()
        board = _tensorboard(out, learner, step if resume else None) if log == "tensorboard" else None
        bar = progress_bar(total=steps, initial=step, desc=f"{name} on {dataset.name}", disable=not progress,
                           dynamic_ncols=True)
        while step < steps:
            logs = learner.update()
            step += 1
            bar.update(1)
            if step % eval_every == 0 or step == steps:
                history.append(_evaluation_row(learner, step, eval_episodes, logs))
                bar.set_postfix(score=f"{history[-1]['normalized_score']:.1f}")
                if board is not None:
                    board.write(history[-1])
                if out is not None:
                    _save(learner, out, history, step, compile)
        bar.close()
        if board is not None:
            board.close()
        return history


def _check_train_arguments(name: str, out: Path | None, precision: str, device: str, *, log: str,
                           **run_arguments) -> str:
    """``train``'s arguments checked before anything is built, read or written; the precision it
    takes (``"auto"`` resolved)."""
    algorithm_class(name)
    precision = resolve_precision(precision, device)
    check_run_arguments(**run_arguments)
    if log not in LOGS:
        raise ValueError(f"log must be one of {', '.join(map(repr, LOGS))}, got {log!r}")
    if log == "tensorboard" and out is None:
        raise ValueError("log='tensorboard' writes into the run folder: pass out_dir (imitate-train --out).")
    if log == "tensorboard":
        TensorBoardLog.writer_class()  # a missing library fails before anything is written
    return precision


def _resume(learner: Learner, checkpoint: Path | None, compile: bool) -> tuple[int, list[dict]]:
    """The learner set to its run's checkpoint (which must be this run's); its step and history."""
    if checkpoint is None:
        raise FileNotFoundError(f"resume=True but there is no checkpoint at {checkpoint}")
    state = checkpoints.load(checkpoint, learner.device)
    checkpoints.check_dataset(checkpoint, state, learner.dataset)
    if (state["name"], state["config"], state["seed"], state["precision"], state["compile"]) != (
            learner.name, dataclasses.asdict(learner.config), learner.seed, learner.precision, compile):
        raise ValueError(f"{checkpoint} is from another run ({state['name']}, seed {state['seed']}, "
                         f"{state['precision']}, compile={state['compile']}, {state['config']}); "
                         f"not resuming it with these options.")
    learner.algorithm.load_state_dict(state["algorithm"])
    learner.generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    return state["step"], state["history"]


def _tensorboard(out: Path, learner: Learner, resume_step: int | None) -> TensorBoardLog:
    if resume_step is None:  # events of a run killed before its first evaluation (prepare_out kept nothing else)
        shutil.rmtree(out / TensorBoardLog.FOLDER, ignore_errors=True)
    return TensorBoardLog(out, learner.algorithm.diagnostics, resume_step)


def _evaluation_row(learner: Learner, step: int, episodes: int, logs: dict[str, torch.Tensor]) -> dict:
    """A history row: the evaluation's scores (``scores``), and the last update's logs."""
    return {"step": step, **scores(learner.dataset, learner.evaluate(episodes)), **{k: float(v) for k, v in logs.items()}}


def _save(learner: Learner, out: Path, history: list[dict], step: int, compile: bool) -> None:
    """The run folder at an evaluation: log.csv, curve.png and the checkpoint (everything a resume needs)."""
    algorithm, dataset = learner.algorithm, learner.dataset
    write_csv_log(history, out / "log.csv")
    plot_curve(history, out / "curve.png", f"{learner.name} on {dataset.name} (seed {learner.seed})",
               algorithm.diagnostics)
    atomic_torch_save(checkpoints.with_integrity(
        {"name": learner.name, "config": dataclasses.asdict(learner.config), "seed": learner.seed,
         "precision": learner.precision, "compile": compile, "step": step,
         "algorithm": algorithm.state_dict(), "generator": learner.generator.get_state(),
         "torch_rng": torch.get_rng_state(), "history": history}, dataset), out / "checkpoint.pt")
