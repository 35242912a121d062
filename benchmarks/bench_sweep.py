"""Wall time of a sweep on Ray against the same runs one after another in one process, and
Ray's own cost per task (start-up, scheduling), measured side by side in one run.

    python benchmarks/bench_sweep.py [--runs 4] [--steps 2000]

The runs: ``bc`` with seeds 0..runs-1 on a small hopper-random+expert variant built from a
throwaway zoo in a temporary Minari root (``imitate_data.testing``'s; the cost of an update does not
depend on the data), evaluated every steps/4 over 5 episodes, final evaluation over 10. First
the in-process reference (``agents.campaign.sweep.run_in_process``, in this process with torch imported
and the data loaded: its best case), then ``agents.campaign.sweep.run_sweep`` from a fresh local
``ray.init()`` (every core) to the last result written, so Ray's start-up is counted. Both
write to their own temporary folders. The load average before and after is printed: other
jobs on the cores lower the ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--algorithm", default="bc")
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    from imitate_data.testing import SMALL, make_zoo

    make_zoo(tmp / "zoo")
    # Before Ray starts: its workers inherit the environment, so they find the same data.
    os.environ.update(IMITATE_DATA_ZOO=str(tmp / "zoo"), MINARI_DATASETS_PATH=str(tmp / "minari"))
    import ray
    import torch

    from agents.campaign.cli import plan
    from agents.campaign.sweep import run_in_process, run_sweep
    from imitate_data import load_dataset

    load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
    torch.set_num_threads(1)

    def runs(folder: str):
        return plan([args.algorithm], ["hopper-random+expert"], list(range(args.runs)), args.steps,
                    eval_every=max(1, args.steps // 4), eval_episodes=5, final_episodes=10, sizes=SMALL,
                    runs_root=tmp / folder / "runs", results_root=tmp / folder / "results")

    def wall_times(runs_) -> list[float]:
        return [json.loads(run.result_path.read_text())["wall_time_s"] for run in runs_]

    load_before = os.getloadavg()
    sequential = runs("sequential")
    start = time.perf_counter()
    run_in_process(sequential)
    t_sequential = time.perf_counter() - start

    parallel = runs("ray")
    start = time.perf_counter()
    ray.init(address="local", include_dashboard=False, log_to_driver=False)  # never a cluster running here
    t_init = time.perf_counter() - start
    cores = int(ray.cluster_resources()["CPU"])
    finished, failed = run_sweep(parallel, progress=False)
    assert not failed and len(finished) == args.runs, failed
    t_ray = time.perf_counter() - start

    @ray.remote(num_cpus=1)
    def nothing() -> None:
        return None

    ray.get(nothing.remote())
    start = time.perf_counter()
    for _ in range(50):
        ray.get(nothing.remote())
    t_noop = (time.perf_counter() - start) / 50
    ray.shutdown()
    load_after = os.getloadavg()

    in_process, in_task = wall_times(sequential), wall_times(parallel)
    # What the cores spent outside the runs' own code, per task: (sweep time after ray.init x
    # cores - the tasks' own time) / tasks. Includes starting the workers' Python and importing
    # torch and the package in them, scheduling, returning results and any idle core at the end.
    busy = min(cores, args.runs)
    overhead = ((t_ray - t_init) * busy - sum(in_task)) / args.runs
    print(f"{args.runs} x {args.algorithm}, {args.steps} steps, tiny hopper-random+expert; {cores} CPUs for Ray; "
          f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    print(f"| one process, one after another | {t_sequential:.1f} s | per run {statistics.mean(in_process):.1f} s |")
    print(f"| Ray, {busy} at a time (incl. ray.init) | {t_ray:.1f} s | per run {statistics.mean(in_task):.1f} s "
          f"inside its task |")
    print(f"speed-up: {t_sequential / t_ray:.2f}x (at most {args.runs / -(-args.runs // busy):.2f}x for equal runs "
          f"on {busy} cores)")
    print(f"Ray overhead: ray.init {t_init:.1f} s; per task {overhead:.2f} s outside the run "
          f"({100 * overhead / statistics.mean(in_task):.1f}% of a run's {statistics.mean(in_task):.1f} s); "
          f"an empty task's round trip on a warm worker {1000 * t_noop:.1f} ms")
    print(f"a run inside a Ray task took {statistics.mean(in_task) / statistics.mean(in_process):.2f}x its "
          f"in-process time (two runs share the machine's caches, memory and any other jobs' cores)")


if __name__ == "__main__":
    main()
