"""Gymnasium and VecEnv wrappers that apply the EvoVLA reward terms of :mod:`evovla_sb3.rewards`."""

from evovla_sb3.wrappers.chunk import VecTemporalEnsemble
from evovla_sb3.wrappers.monitor import HallucinationMonitor
from evovla_sb3.wrappers.providers import (
    DiscoversePoseProvider,
    ImageProvider,
    MissingImageError,
    MissingPoseError,
    ObservationImageProvider,
    ObservationPoseProvider,
    PoseProvider,
    RenderImageProvider,
)
from evovla_sb3.wrappers.shaping import (
    CappedExploration,
    IntrinsicReward,
    MemoryGatedProgress,
    PoseCuriosity,
    StageAlignedReward,
)
from evovla_sb3.wrappers.stack import shape_env
from evovla_sb3.wrappers.vec import VecEvoVLAReward

__all__ = [
    "CappedExploration",
    "DiscoversePoseProvider",
    "HallucinationMonitor",
    "ImageProvider",
    "IntrinsicReward",
    "MemoryGatedProgress",
    "MissingImageError",
    "MissingPoseError",
    "ObservationImageProvider",
    "ObservationPoseProvider",
    "PoseCuriosity",
    "PoseProvider",
    "RenderImageProvider",
    "StageAlignedReward",
    "VecEvoVLAReward",
    "VecTemporalEnsemble",
    "shape_env",
]
