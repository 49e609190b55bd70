"""Stage 1 of VPCPM: reward-free datasets, encoder pretraining and the quality probe.

This sub-system produces encoder artifacts (:func:`sb3_vpcpm.artifacts.save_encoder`); it never imports
the RL side (algorithms, policies, buffers).
"""

from sb3_vpcpm.pretraining.collect import collect_dataset, default_transitions
from sb3_vpcpm.pretraining.dataset import (
    DatasetError,
    TransitionDataset,
    dataset_fingerprint,
    load_dataset,
    load_datasets,
    write_dataset,
    write_episode,
)
from sb3_vpcpm.pretraining.objectives import OBJECTIVES, Objective, get_objective_class
from sb3_vpcpm.pretraining.probe import ProbeResult, probe_encoder, write_probe_to_artifact
from sb3_vpcpm.pretraining.trainer import NonFiniteLossError, VPCPMPretrainer, load_checkpoint_encoder, pretrain_encoder

__all__ = [
    "OBJECTIVES",
    "DatasetError",
    "NonFiniteLossError",
    "Objective",
    "ProbeResult",
    "TransitionDataset",
    "VPCPMPretrainer",
    "collect_dataset",
    "dataset_fingerprint",
    "default_transitions",
    "get_objective_class",
    "load_checkpoint_encoder",
    "load_dataset",
    "load_datasets",
    "pretrain_encoder",
    "probe_encoder",
    "write_dataset",
    "write_episode",
    "write_probe_to_artifact",
]
