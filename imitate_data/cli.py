"""imitate-data list | build NAME... | info NAME | verify NAME | export NAME --format d4rl|minari

build, info, verify and export take ``--source d4rl|minari`` for imported data (see ``sources``)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from imitate_data import sources, storage
from imitate_data.dataset import load_dataset, load_splits, make_ready
from imitate_data.envs import EnvironmentUnavailable
from imitate_data.errors import DatasetError
from imitate_data.registry import SUITES, DatasetSizes


def _disk_mb(dataset_id: str) -> float:
    folder = storage.dataset_path(dataset_id)
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink()) / 1e6


def cmd_list(args: argparse.Namespace) -> int:
    """Every dataset and its state, then the imports found; one that cannot be read is named,
    and the others still listed."""
    broken: list[str] = []
    for imported in (False, True):
        lines = [line for source in sources.SOURCES.values() if source.imported == imported
                 for line in source.listed(args.sizes, broken, args.suite)]
        if imported and lines:
            print("\nimported (--source):")
        for line in lines:
            print(line)
    for line in broken:
        print(f"imitate-data: broken: {line}", file=sys.stderr)
    return 1 if broken else 0


def _inputs(args: argparse.Namespace) -> sources.Inputs:
    return sources.Inputs(parse_files(args.file), args.d4rl_dir, args.download)


def cmd_build(args: argparse.Namespace) -> int:
    source = sources.get(args.source)
    for name in args.names:
        plan = source.plan(sources.composition(name, source), args.sizes, _inputs(args))
        source.build(plan, progress=not args.quiet, force=args.force, jobs=args.jobs)
        make_ready(source, plan, build=False)  # anything the build could not mend is an error, with its fix
        print(f"{plan.composition.name}: ready")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    source = sources.get(args.source)
    plan = source.recorded(sources.composition(args.name, source), args.sizes)
    comp, recipe, problems = plan.composition, plan.recipe, source.status(plan)
    info = {"name": comp.name, "source": args.source, "status": "ready" if not problems else problems,
            "minari_ids": recipe.split_ids,
            "sources": {"offline": recipe.offline_source, "expert": recipe.expert_source}}
    if not problems:
        ds = load_splits(comp, args.sizes, recipe.split_ids)
        meta = ds.metadata
        info.update({
            "offline_transitions": len(ds.offline), "offline_episodes": ds.offline.num_episodes,
            "expert_transitions_in_offline": int(ds.offline.is_expert.sum()),
            "expert_split_transitions": len(ds.expert),
            "ref_min_score": ds.ref_min_score, "ref_max_score": ds.ref_max_score,
            "d4rl_ref_scores": [meta.get("d4rl_ref_min_score"), meta.get("d4rl_ref_max_score")],
            "content_sha256": meta["content_sha256"],
            **source.info(comp, meta),
            "disk_mb": {sid: round(_disk_mb(sid), 1)
                        for sid in [recipe.offline_source, recipe.expert_source, *recipe.split_ids.values()]},
        })
    print(json.dumps(info, indent=2))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from imitate_data.verify import repair, verify

    comp = sources.composition(args.name, sources.get(args.source))
    problems = verify(comp.name, args.sizes, progress=not args.quiet, source=args.source)
    if not problems:
        print(f"{comp.name}: OK (checksums, Minari integrity rules, caches)")
        return 0
    print(f"{comp.name}: {len(problems)} problem(s):")
    for p in problems:
        print(f"  - {p}")
    print(f"Repair with: {repair(comp.name, problems, args.sizes, args.source)}")
    return 1


def parse_files(items: list[str] | None) -> dict[str, str] | None:
    """``["random=a.hdf5", "expert=b.hdf5"]`` -> ``{"random": "a.hdf5", "expert": "b.hdf5"}``."""
    if not items:
        return None
    files: dict[str, str] = {}
    for item in items:
        level, sep, path = item.partition("=")
        if not sep or not level.strip() or not path.strip():
            raise ValueError(f"--file: bad item {item!r}; use LEVEL=PATH, e.g. expert=hopper_expert-v2.hdf5")
        if level.strip() in files:
            raise ValueError(f"--file: {level.strip()} is given twice ({files[level.strip()]} and {path.strip()}); "
                             "give each level once.")
        files[level.strip()] = path.strip()
    return files


_GIVEN = "_options_given"  # the namespace entry where _StoreOnce records what was given


class _StoreOnce(argparse._StoreAction):
    """An option of one value that refuses a second: argparse would keep the last without a word."""

    def __call__(self, parser, namespace, values, option_string=None):
        given = namespace.__dict__.setdefault(_GIVEN, {})
        if self.dest in given:
            raise argparse.ArgumentError(self, f"given twice ({given[self.dest]!r}, then {values!r}); give it once")
        given[self.dest] = values
        super().__call__(parser, namespace, values, option_string)


def parse_arguments(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args(argv)``, except that an option taking a value (``--steps 10``, its
    subcommands' too) given twice is an error; those meant to repeat (``action="append"``:
    ``--set``, ``--file``) still do, and refuse a repeated key themselves."""
    def once(p: argparse.ArgumentParser) -> None:
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    once(sub)
            elif type(action) is argparse._StoreAction and action.option_strings:
                action.__class__ = _StoreOnce

    once(parser)
    args = parser.parse_args(argv)
    vars(args).pop(_GIVEN, None)
    return args


def _load(args, name: str):
    return load_dataset(name, progress=not args.quiet, sizes=args.sizes, source=args.source,
                        files=parse_files(args.file), folder=args.d4rl_dir, download=args.download)


def cmd_export(args: argparse.Namespace) -> int:
    from imitate_data.export import export_d4rl, export_minari

    ds = _load(args, args.name)
    if args.format == "d4rl":
        for path in export_d4rl(ds, args.output or Path(".")):
            print(path)
    else:
        for dataset_id in export_minari(ds, args.id, args.output):
            print(dataset_id)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="imitate-data", description="Offline imitation benchmark datasets.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="the 12 datasets and whether each is built (--suite: the goal-conditioned ones)")
    p.add_argument("--suite", choices=[*SUITES, "all"], default="locomotion",
                   help="locomotion (the 12 of Table 1, default), goal-conditioned (PointMaze, Fetch) or all")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("build", help="record and compose datasets from the policy zoo (or import them: --source)")
    p.add_argument("names", nargs="+")
    p.add_argument("--force", action="store_true", help="re-record (or re-import) the sources too")
    p.add_argument("--jobs", type=int, default=1, help="processes that record (default 1; the bytes are the same "
                   "whatever the number; 2 on two free cores about halves the recording time)")
    p.set_defaults(func=cmd_build)
    p = sub.add_parser("info", help="sizes, reference scores, checksum, disk use")
    p.add_argument("name")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("verify", help="re-check checksums and Minari's integrity rules")
    p.add_argument("name")
    p.set_defaults(func=cmd_verify)
    p = sub.add_parser("export", help="write the splits in another layout")
    p.add_argument("name")
    p.add_argument("--format", choices=["d4rl", "minari"], required=True,
                   help="d4rl: one HDF5 per split in D4RL's layout; minari: one standalone Minari dataset per split")
    p.add_argument("--output", type=Path, default=None,
                   help="d4rl: the folder (default .); minari: the Minari root (default: the current one)")
    p.add_argument("--id", default=None, help="minari: id prefix, the splits become PREFIX/offline-v0 and PREFIX/expert-v0")
    p.set_defaults(func=cmd_export)
    for command in ("build", "info", "verify", "export"):
        p = sub.choices[command]
        p.add_argument("--source", choices=list(sources.SOURCES), default=sources.DEFAULT,
                       help="our zoo's data (default), or data imported from D4RL's files or Minari datasets")
    for command in ("build", "export"):
        p = sub.choices[command]
        p.add_argument("--file", action="append", metavar="LEVEL=PATH", help="--source d4rl: a D4RL file per level")
        p.add_argument("--d4rl-dir", default=None, help="--source d4rl: the folder holding hopper_random-v2.hdf5 ...")
        p.add_argument("--download", action="store_true", help="--source minari: let Minari download missing datasets")
    for p in sub.choices.values():
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        p.add_argument("--sizes", default=None, help="a non-canonical variant, e.g. "
                       "offline_steps=5000,expert_trajectories=3 (its own Minari namespace)")
    args = parse_arguments(parser, argv)
    try:
        if args.command == "export" and args.format == "d4rl" and args.id is not None:
            raise ValueError("--id names Minari datasets: it goes with --format minari, not d4rl (whose files are "
                             "named after the dataset in --output).")
        args.sizes = DatasetSizes.parse(args.sizes)
        return args.func(args)
    except (ValueError, DatasetError, FileNotFoundError, EnvironmentUnavailable) as e:
        print(f"imitate-data: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
