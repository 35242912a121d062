"""imitate-data: the ReCOIL/SMODICE offline imitation benchmarks, built locally in Minari format.

    from imitate_data import load_dataset
    ds = load_dataset("hopper-random+expert")   # offline mixture + 1000 expert transitions
    env = ds.make_env()
    ds.normalize_score(episode_return)           # 0 = random policy, 100 = expert

The names here are the dataset API. What the learners in ``agents`` share with the zoo's trainer
(the network pieces in ``nn``, the evaluation routine in ``collect``, the atomic writes and locks
in ``files``, ...) they import from those modules by name; ``tests/test_imports.py`` lists which.
"""
from imitate_data.dataset import ImitationDataset, build_dataset, load_dataset
from imitate_data.envs import EnvironmentUnavailable
from imitate_data.errors import DatasetError, FolderInUse
from imitate_data.registry import Composition, DatasetSizes, list_datasets
from imitate_data.registry import parse_name as parse_dataset_name
from imitate_data.sources.base import package_version
from imitate_data.sources.minari import robotics_datasets
from imitate_data.transitions import BATCH_KEYS, TorchTransitions, Transitions
from imitate_data.wrappers import AbsorbingState, NormalizedScore, StandardizeObservation, add_absorbing_state

__version__ = package_version()  # what builds and sweep results record as package_version

__all__ = [
    "__version__", "BATCH_KEYS", "AbsorbingState", "Composition", "DatasetError", "DatasetSizes", "EnvironmentUnavailable",
    "ImitationDataset", "NormalizedScore", "StandardizeObservation", "TorchTransitions", "Transitions",
    "FolderInUse", "add_absorbing_state", "build_dataset", "list_datasets", "load_dataset", "parse_dataset_name",
    "robotics_datasets",
]
