"""Time to get a composition ready for training, against flattening it with Minari, and the
cost of a 256-transition batch; measured side by side in one run.

    taskset -c 0 python benchmarks/bench_load.py --name hopper-random+expert [--sizes offline_steps=...]

"ours, warm" is ``load_dataset`` on a built dataset (maps the transition cache) plus one
batch; "minari" is ``minari.load_dataset`` on the same offline split plus ``iterate_episodes``
into the same flat arrays (what users otherwise write by hand).

"first load" copies the composition's sources and splits without their transition caches into a
scratch root (``--scratch``, default a temporary folder; the copy is not timed) and times
``load_dataset`` there: it flattens both splits (``transition_cache.flatten``, every episode checked by its
sha256) and writes their caches. The flatten alone is also printed in CPU seconds, which the
other jobs of a shared machine inflate less than wall time.

What dominated the first load (profile of 45,075 episodes, hopper-random+expert, 53 s before):
opening HDF5 objects, about 225k datasets and 45k groups. libhdf5 takes 20-50 us per dataset open
(the same through ctypes as through h5py's low-level API), so no reader that opens each dataset
gets under 5-10 s; h5py's high-level objects doubled that. What removed it:
``imitate_data.hdf5_direct`` walks the files' own structures (version-1 object headers,
symbol-table groups, contiguous storage) on a memory map and views the arrays in place; a
dataset whose header equals the first episode's outside its dimensions and address is read
from a template. What is left: Python per episode (header walk, sha256, nine slice copies)
and listing the split's 45k external links through h5py (about 15 us each).

The cache is checked on load: its files' sha256 the first time (and after any change to
them), then only their (inode, size, mtime, ctime) against the stamp that check left. "first
load after a change" removes the stamps before each call, so it measures the full check.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import minari
import numpy as np
import torch

from imitate_data import DatasetSizes, load_dataset
from imitate_data.sources import zoo


def ours(name, sizes) -> float:
    start = time.perf_counter()
    ds = load_dataset(name, build=False, sizes=sizes)
    ds.offline.sample(256, np.random.default_rng(0))
    return time.perf_counter() - start


def ours_unverified(name, sizes, split_ids) -> float:
    """``ours`` as the first load after the cache changed: no stamp, every file hashed."""
    from imitate_data import storage, transition_cache

    for sid in split_ids:
        (storage.dataset_path(sid) / transition_cache.CACHE_DIR / transition_cache.STAMP_FILE).unlink(missing_ok=True)
    transition_cache._VERIFIED.clear()
    return ours(name, sizes)


def with_minari(dataset_id: str) -> float:
    start = time.perf_counter()
    dataset = minari.load_dataset(dataset_id)
    keys = ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts")
    parts = {k: [] for k in keys}
    for episode in dataset.iterate_episodes():
        parts["observations"].append(episode.observations[:-1])
        parts["next_observations"].append(episode.observations[1:])
        parts["actions"].append(episode.actions)
        parts["rewards"].append(episode.rewards)
        parts["terminals"].append(episode.terminations)
        parts["timeouts"].append(episode.truncations)
    flat = {k: np.concatenate(v) for k, v in parts.items()}
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(flat["rewards"]), 256)
    {k: v[idx] for k, v in flat.items()}
    return time.perf_counter() - start


def first_load(name: str, sizes, dataset_ids: list[str], scratch: Path) -> tuple[float, float]:
    """(seconds of ``load_dataset`` in a copy of the datasets without caches, CPU seconds of
    flattening the offline split there)."""
    import shutil

    from imitate_data import storage, transition_cache

    root = scratch / "minari"
    shutil.rmtree(root, ignore_errors=True)
    for sid in dataset_ids:
        shutil.copytree(storage.dataset_path(sid), root / sid, ignore=shutil.ignore_patterns(transition_cache.CACHE_DIR))
    with storage.minari_env(root):
        start = time.perf_counter()
        ds = load_dataset(name, build=True, sizes=sizes, progress=False)
        ds.offline.sample(256, np.random.default_rng(0))
        wall = time.perf_counter() - start
        cpu = time.process_time()
        transition_cache.flatten(ds.minari_ids["offline"])
        cpu = time.process_time() - cpu
    shutil.rmtree(root)
    return wall, cpu


def per_call_us(fn, calls: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", default="hopper-random+expert")
    parser.add_argument("--sizes", default=None)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scratch", type=Path, default=None, help="a folder for the first-load copies "
                        "(default: a temporary folder)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = DatasetSizes.parse(args.sizes)
    ds = load_dataset(args.name, sizes=sizes)  # builds it if needed (not timed)
    from imitate_data import storage, transition_cache

    ours(args.name, sizes)  # leaves the stamps
    ours_s = statistics.median(ours(args.name, sizes) for _ in range(args.repeats))
    check_s = statistics.median(ours_unverified(args.name, sizes, ds.minari_ids.values()) for _ in range(args.repeats))
    cache_mb = sum(p.stat().st_size for sid in ds.minari_ids.values()
                   for p in (storage.dataset_path(sid) / transition_cache.CACHE_DIR).glob("*.npy")) / 1e6
    minari_s = statistics.median(with_minari(ds.minari_ids["offline"]) for _ in range(max(1, args.repeats // 2)))
    recipe = zoo.recipe(ds.composition, sizes)
    copied = [recipe.offline_source, recipe.expert_source, *ds.minari_ids.values()]
    if args.scratch:
        Path(args.scratch).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.scratch) as scratch:
        firsts = [first_load(args.name, sizes, copied, Path(scratch)) for _ in range(max(1, args.repeats // 2))]
    first_s = statistics.median(wall for wall, _ in firsts)
    flatten_cpu = statistics.median(cpu for _, cpu in firsts)
    rng = np.random.default_rng(0)
    memory = ds.offline.to_memory()
    on_torch = ds.offline.to_torch()
    generator = torch.Generator().manual_seed(0)
    print(f"{args.name}: {len(ds.offline)} offline transitions in {ds.offline.num_episodes} episodes")
    print(f"  ready for training, ours (warm)   {ours_s * 1e3:9.1f} ms   (cache checked by its stamp)")
    print(f"  first load after a change         {check_s * 1e3:9.1f} ms   (sha256 of the {cache_mb:.0f} MB cache: "
          f"{cache_mb / max(check_s - ours_s, 1e-9):.0f} MB/s)")
    print(f"  minari load + iterate_episodes    {minari_s * 1e3:9.1f} ms   ratio {minari_s / ours_s:.0f}x faster")
    print(f"  first load (flatten + caches)     {first_s * 1e3:9.1f} ms   ratio to minari {minari_s / first_s:.1f}x "
          f"faster (offline split's flatten: {flatten_cpu:.2f} CPU s)")
    print(f"  256-batch, memory-mapped cache    {per_call_us(lambda: ds.offline.sample(256, rng), 2000):9.1f} us")
    print(f"  256-batch, to_memory()            {per_call_us(lambda: memory.sample(256, rng), 2000):9.1f} us")
    print(f"  256-batch, to_torch() on cpu      {per_call_us(lambda: on_torch.sample(256, generator), 2000):9.1f} us")


if __name__ == "__main__":
    main()
