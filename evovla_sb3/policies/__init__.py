"""The EvoVLA policy: features extractor with pluggable backbones, action chunk, dual critics."""

from evovla_sb3.policies.evovla_policy import DUAL_METHODS, EvoVLAPolicy
from evovla_sb3.policies.extractor import (
    BACKBONES,
    EvoVLAExtractor,
    PrivilegedObservationError,
    register_backbone,
)

__all__ = [
    "BACKBONES",
    "DUAL_METHODS",
    "EvoVLAExtractor",
    "EvoVLAPolicy",
    "PrivilegedObservationError",
    "register_backbone",
]
