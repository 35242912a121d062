"""imitate-data list | build NAME... | info NAME | verify NAME | export NAME --format d4rl|minari

build, info, verify and export take ``--source d4rl|minari`` for imported data (see ``importers``)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from imitate_data import compose, importers, storage
from imitate_data.dataset import build_dataset, load_dataset, load_splits
from imitate_data.registry import Composition, DatasetSizes, list_datasets, parse_name


def _disk_mb(dataset_id: str) -> float:
    folder = storage.dataset_path(dataset_id)
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink()) / 1e6


def _recipe(args) -> tuple[Composition, compose.SplitRecipe, list[str]]:
    """The composition, its recipe and what keeps it from being ready, for zoo data or an import."""
    if args.source == "zoo":
        comp = parse_name(args.name)
        return comp, compose.recipe(comp, args.sizes), compose.status(comp, args.sizes)
    comp, _ = importers.composition(args.name, args.source)
    recipe = importers.imported_recipe(args.name, args.source, args.sizes)
    return comp, recipe, compose.splits_status(recipe)


def cmd_list(args) -> int:
    """Every dataset and its state; one that cannot be read is named, and the others still listed."""
    broken: list[str] = []
    for name in list_datasets():
        try:
            problems = compose.status(parse_name(name), args.sizes)
        except (storage.DatasetError, ValueError) as e:
            broken.append(f"{name}: {e}")
            print(f"{name:32s} broken (below)")
            continue
        print(f"{name:32s} {'ready' if not problems else 'not built'}")
    imported = importers.imported_compositions(broken)
    if imported:
        print("\nimported (--source):")
    for source, sizes, recipe in imported:
        try:
            ready = not compose.splits_status(recipe)
        except (storage.DatasetError, ValueError) as e:
            broken.append(f"{recipe.name} --source {source}: {e}")
            ready = None
        state = "ready" if ready else "incomplete" if ready is not None else "broken (below)"
        print(f"{recipe.name:32s} {state}  --source {source}  ({importers.namespace(source, sizes)})")
    for line in broken:
        print(f"imitate-data: broken: {line}", file=sys.stderr)
    if broken:
        print("imitate-data: `imitate-data verify NAME` says how to repair each.", file=sys.stderr)
    return 1 if broken else 0


def cmd_build(args) -> int:
    for name in args.names:
        if args.source == "zoo":
            build_dataset(name, args.sizes, force=args.force, progress=not args.quiet, jobs=args.jobs)
        else:
            _load(args, name)  # imports what is missing or changed
        print(f"{importers.composition(name, args.source)[0].name}: ready")
    return 0


def cmd_info(args) -> int:
    comp, recipe, problems = _recipe(args)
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
            **({"zoo": meta["imitate_data"]["zoo"]} if args.source == "zoo" else
               {"inputs": meta["imitate_data"]["inputs"], "evaluation_note": ds.evaluation_note}),
            "disk_mb": {sid: round(_disk_mb(sid), 1)
                        for sid in [recipe.offline_source, recipe.expert_source, *recipe.split_ids.values()]},
        })
    print(json.dumps(info, indent=2))
    return 0


def cmd_verify(args) -> int:
    from imitate_data.verify import repair, verify

    comp, _ = importers.composition(args.name, args.source)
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
    files = {}
    for item in items:
        level, sep, path = item.partition("=")
        if not sep or not level.strip() or not path.strip():
            raise ValueError(f"--file: bad item {item!r}; use LEVEL=PATH, e.g. expert=hopper_expert-v2.hdf5")
        files[level.strip()] = path.strip()
    return files


def _load(args, name: str):
    return load_dataset(name, progress=not args.quiet, sizes=args.sizes, source=args.source,
                        files=parse_files(args.file), folder=args.d4rl_dir, download=args.download)


def cmd_export(args) -> int:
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
    sub.add_parser("list", help="the 12 datasets and whether each is built").set_defaults(func=cmd_list)
    p = sub.add_parser("build", help="record and compose datasets from the policy zoo")
    p.add_argument("names", nargs="+")
    p.add_argument("--force", action="store_true", help="re-record the sources too")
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
        p.add_argument("--source", choices=["zoo", *importers.SOURCES], default="zoo",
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
    args = parser.parse_args(argv)
    try:
        args.sizes = DatasetSizes.parse(args.sizes)
        return args.func(args)
    except (ValueError, storage.DatasetError, FileNotFoundError, importers.EnvironmentUnavailable) as e:
        print(f"imitate-data: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
