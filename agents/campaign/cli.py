"""Sweeps: many (algorithm, dataset, seed) runs, each one Ray task, from one machine to a cluster.

    imitate-sweep run --algorithms recoil smodice oril rce --datasets all --seeds 0 1 2 --steps 100000
    imitate-sweep status [--steps 100000]
    imitate-sweep table [--steps 100000] [--out results/table1]

Each command's work is the campaign's: ``run`` the Ray driver (``sweep.run_sweep``), ``status``
its grid (``sweep.run_states``), ``table`` the results file and figure (``render.write_table``).
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
import sys
from pathlib import Path

from agents.campaign.render import write_table
from agents.campaign.results import RESULTS_ROOT, RUNS_ROOT
from agents.campaign.runs import Run, stand_ins
from agents.campaign.sweep import import_ray, run_states, run_sweep, status_line
from agents.loop import make_config
from agents.options import options_of
from agents.registry import ALGORITHMS
from imitate_data import DatasetError, DatasetSizes, list_datasets
from imitate_data.cli import parse_arguments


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
            import_ray()  # before anything else: one line naming the extra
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
                print(status_line(*state, args.results, args.runs, standing))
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
