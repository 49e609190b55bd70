"""Stage 1 of VPCPM: reward-free datasets and encoder pretraining."""

from sb3_vpcpm.pretraining.collect import collect_dataset, default_transitions
from sb3_vpcpm.pretraining.dataset import (
    DatasetError,
    TransitionDataset,
    load_dataset,
    load_datasets,
    write_dataset,
    write_episode,
)

__all__ = [
    "DatasetError",
    "TransitionDataset",
    "collect_dataset",
    "default_transitions",
    "load_dataset",
    "load_datasets",
    "write_dataset",
    "write_episode",
]
