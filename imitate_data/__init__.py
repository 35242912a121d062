"""imitate-data: the ReCOIL/SMODICE offline imitation benchmarks, built locally in Minari format.

    from imitate_data import load_dataset
    ds = load_dataset("hopper-random+expert")   # offline mixture + 1000 expert transitions
    env = ds.make_env()
    ds.normalize_score(episode_return)           # 0 = random policy, 100 = expert
"""
from imitate_data.dataset import ImitationDataset, build_dataset, load_dataset
from imitate_data.importers import EnvironmentUnavailable, robotics_datasets
from imitate_data.registry import DatasetSizes, list_datasets
from imitate_data.storage import DatasetError
from imitate_data.transitions import BATCH_KEYS, TorchTransitions, Transitions
from imitate_data.wrappers import AbsorbingState, NormalizedScore, StandardizeObservation, add_absorbing_state

__all__ = [
    "BATCH_KEYS", "AbsorbingState", "DatasetError", "DatasetSizes", "EnvironmentUnavailable", "ImitationDataset", "NormalizedScore",
    "StandardizeObservation", "TorchTransitions", "Transitions", "add_absorbing_state", "build_dataset",
    "list_datasets", "load_dataset", "robotics_datasets",
]
