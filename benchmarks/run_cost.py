"""What one Table 1 run of each method costs, before the campaign runs it (issue 17: "measure each
method's cost per 100k steps first and write the budget").

For each algorithm and task, on the task's ``random+expert`` cell with the campaign's settings
(``train(precision="bf16", compile=True)``, the task's defaults), this times the parts of a run
separately, in the order the loop does them:

* the discriminator pretraining of the methods that have one (``disc_steps`` updates, its
  compilation included, as a run pays it once);
* the agent's updates: ``--warmup`` updates (compilation) untimed, then ``--updates`` timed;
* evaluation: ``--eval-steps`` environment steps of the algorithm's deterministic policy through
  the same wrappers as ``agents.loop.evaluate``; a run's evaluations are costed as if every
  episode lasted the full 1000 steps (the worst case: 10 x 10 periodic + 50 final episodes).

projected run = pretraining + (steps - disc_steps) x seconds per update + 150000 x seconds per
environment step. The projections are measured on whatever else the machine runs (during the
campaign: its two runs), so the script also projects ``recoil`` and divides by the median wall
time of recoil's committed 100k runs (``results/runs/recoil``) on the same task: that ratio,
measured in the same process, converts every projection into the campaign's conditions.

    python benchmarks/run_cost.py [--algorithms recoil smodice oril rce bc ivlearn] [--tasks hopper ...]

It writes ``results/run_cost.json``, which ``imitate-sweep table`` shows in its budget for the
algorithms that have no timed 100k run yet.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from agents import ALGORITHMS
from agents.compile import compile_losses
from agents.data import prepare
from agents.loop import make_config, update_precision
from agents.table import load_results
from imitate_data import atomic_file, load_dataset

RESULTS = Path(__file__).resolve().parents[1] / "results"
EVALUATION_EPISODES = 10 * 10 + 50  # ten periodic evaluations of 10 episodes, one final of 50
EPISODE_STEPS = 1000


def time_updates(algorithm, data, generator, autocast, count: int) -> float:
    """Seconds for ``count`` updates of the loop's body (sample, then update)."""
    start = time.perf_counter()
    for _ in range(count):
        batch = data.sample(algorithm.batch_sizes, generator, algorithm.batch_keys)
        with autocast:
            algorithm.update(batch)
    return time.perf_counter() - start


def time_env_steps(algorithm, data, dataset, count: int, seed: int = 0) -> float:
    """Seconds per environment step of deterministic actions, as ``agents.loop.evaluate`` acts."""
    with data.wrap_env(dataset.make_env()) as env, torch.no_grad():
        obs, _ = env.reset(seed=seed)
        start = time.perf_counter()
        for _ in range(count):
            action = algorithm.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy().clip(-1.0, 1.0)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
        return (time.perf_counter() - start) / count


def measure(name: str, dataset, steps: int, warmup: int, updates: int, eval_steps: int) -> dict:
    algorithm_cls = ALGORITHMS[name]
    cfg = make_config(algorithm_cls, algorithm_cls.task_defaults(dataset.composition.task))
    torch.manual_seed(0)
    data = prepare(dataset, getattr(cfg, "standardize", False), getattr(cfg, "absorbing", False))
    algorithm = algorithm_cls(data.obs_dim, data.act_dim, cfg, steps)
    compile_losses(algorithm)
    generator = torch.Generator().manual_seed(0)
    autocast = update_precision("cpu", "bf16")
    disc_steps = getattr(cfg, "disc_steps", 0)
    pretraining = time_updates(algorithm, data, generator, autocast, disc_steps)
    time_updates(algorithm, data, generator, autocast, warmup)
    per_update = time_updates(algorithm, data, generator, autocast, updates) / updates
    per_env_step = time_env_steps(algorithm, data, dataset, eval_steps)
    evaluation = EVALUATION_EPISODES * EPISODE_STEPS * per_env_step
    return {"algorithm": name, "task": dataset.composition.task, "dataset": dataset.name,
            "config": dataclasses.asdict(cfg), "disc_steps": disc_steps,
            "pretraining_s": pretraining, "update_s": per_update, "env_step_s": per_env_step,
            "projected_s": pretraining + (steps - disc_steps) * per_update + evaluation}


def recoil_wall_times(results_root: Path, steps: int) -> dict[str, float]:
    """Median wall time per task of recoil's committed runs at ``steps`` that did not resume."""
    walls: dict[str, list[float]] = {}
    for result in load_results(results_root):
        if (result["algorithm"], result["steps"], result["precision"]) == ("recoil", steps, "bf16") \
                and result.get("compile") and not result.get("resumed_from_step"):
            walls.setdefault(result["dataset"].split("-")[0], []).append(result["wall_time_s"])
    return {task: statistics.median(w) for task, w in walls.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algorithms", nargs="*", default=["recoil", "smodice", "oril", "rce", "bc", "ivlearn"])
    parser.add_argument("--tasks", nargs="*", default=["hopper", "halfcheetah", "walker2d", "ant"])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--eval-steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS / "run_cost.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    algorithms = list(dict.fromkeys(["recoil", *args.algorithms]))  # recoil calibrates
    rows = []
    with tqdm(total=len(algorithms) * len(args.tasks), desc="run cost") as bar:
        for task in args.tasks:
            dataset = load_dataset(f"{task}-random+expert")
            for name in algorithms:
                bar.set_postfix_str(f"{name} on {task}")
                rows.append(measure(name, dataset, args.steps, args.warmup, args.updates, args.eval_steps))
                bar.update(1)
    measured = recoil_wall_times(RESULTS / "runs", args.steps)
    # One factor for every task: the tasks recoil has finished runs on (projection -> campaign).
    ratios = [measured[r["task"]] / r["projected_s"] for r in rows
              if r["algorithm"] == "recoil" and r["task"] in measured]
    factor = statistics.median(ratios) if ratios else 1.0
    print(f"calibration: recoil's committed 100k wall time / its projection here = {factor:.2f} "
          f"(tasks {', '.join(sorted(measured)) or 'none: uncalibrated'})")
    print(f"{'algorithm':10s} {'task':12s} {'update ms':>9s} {'pretrain s':>10s} {'env step ms':>11s} "
          f"{'projected h':>11s} {'calibrated h':>12s}")
    for r in rows:
        r["calibrated_s"] = r["projected_s"] * factor
        print(f"{r['algorithm']:10s} {r['task']:12s} {1e3 * r['update_s']:9.2f} {r['pretraining_s']:10.1f} "
              f"{1e3 * r['env_step_s']:11.3f} {r['projected_s'] / 3600:11.2f} {r['calibrated_s'] / 3600:12.2f}")
    summary = {}
    for name in algorithms:
        per_task = {r["task"]: r["calibrated_s"] / 3600 for r in rows if r["algorithm"] == name}
        # 36 runs = 3 cells x 3 seeds on each of the four tasks
        summary[name] = {"core_hours_per_run": per_task, "core_hours_36_runs": 9 * sum(per_task.values())
                         if len(per_task) == 4 else None}
        print(f"{name}: core-hours per run " + ", ".join(f"{t} {h:.2f}" for t, h in per_task.items())
              + (f"; 36 runs {summary[name]['core_hours_36_runs']:.0f}" if len(per_task) == 4 else ""))
    report = {"command": "python benchmarks/run_cost.py " + " ".join(
                  f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
                  for k, v in vars(args).items() if k != "out"),
              "steps": args.steps, "calibration": factor, "recoil_wall_s": measured,
              "torch_version": torch.__version__, "measurements": rows, "summary": summary}
    with atomic_file(args.out) as tmp:
        Path(tmp).write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
