"""imitate-data: the ReCOIL/SMODICE offline imitation benchmarks, built locally in Minari format.

    from imitate_data import load_dataset
    ds = load_dataset("hopper-random+expert")   # offline mixture + 1000 expert transitions
    env = ds.make_env()
    ds.normalize_score(episode_return)           # 0 = random policy, 100 = expert

Besides the data, the face also holds what the learners in ``agents`` share with the zoo's
trainer (``agents`` imports nothing else from this package): the network pieces and the
Gaussian policy density (``nn``), the evaluation routine (``roll_out``, ``episode_returns``), the atomic
writes, locks and checked ``torch.load`` of run folders and what bounds the options that ask for
cores or memory (``files``), and the parsing of repeated command-line options (``cli``).
"""
from imitate_data.collect import Rollouts, episode_returns, roll_out
from imitate_data.dataset import ImitationDataset, build_dataset, load_dataset
from imitate_data.envs import EnvironmentUnavailable
from imitate_data.cli import parse_arguments
from imitate_data.errors import DatasetError, FolderInUse
from imitate_data.files import (TensorFileError, atomic_file, atomic_torch_save, atomic_write_text, available_memory,
                                check_folder, file_lock, format_bytes, load_tensors, machine_cores)
from imitate_data.nn import (LOG_STD_MAX, LOG_STD_MIN, FP32Linear, TwinQ, gaussian_log_density, orthogonal_init,
                             tanh_log_det)
from imitate_data.progress import progress_bar
from imitate_data.registry import Composition, DatasetSizes, list_datasets
from imitate_data.registry import parse_name as parse_dataset_name
from imitate_data.sources.base import package_version
from imitate_data.sources.minari import robotics_datasets
from imitate_data.transitions import BATCH_KEYS, TorchTransitions, Transitions
from imitate_data.wrappers import AbsorbingState, NormalizedScore, StandardizeObservation, add_absorbing_state

__version__ = package_version()  # what builds and sweep results record as package_version

__all__ = [
    "__version__", "BATCH_KEYS", "AbsorbingState", "Composition", "DatasetError", "DatasetSizes", "EnvironmentUnavailable",
    "ImitationDataset", "NormalizedScore", "Rollouts", "StandardizeObservation", "TorchTransitions", "Transitions",
    "add_absorbing_state", "build_dataset", "list_datasets", "load_dataset", "parse_dataset_name", "robotics_datasets",
    "roll_out",
    # shared with agents (see above)
    "FP32Linear", "FolderInUse", "LOG_STD_MAX", "LOG_STD_MIN", "TensorFileError", "TwinQ", "atomic_file",
    "atomic_torch_save", "atomic_write_text", "available_memory", "check_folder", "episode_returns", "file_lock",
    "format_bytes", "gaussian_log_density", "load_tensors", "machine_cores", "orthogonal_init",
    "parse_arguments", "progress_bar", "tanh_log_det",
]
