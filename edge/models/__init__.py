"""The model zoo (torch): 5 feature extractors × 4 recurrent cores."""

from edge.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from edge.models.config import ARCHITECTURES, CORES, EXTRACTORS, ModelConfig, ModelConfigError
from edge.models.policy import Policy, build_model, parameter_count

__all__ = [
    "ARCHITECTURES",
    "CORES",
    "EXTRACTORS",
    "CheckpointError",
    "ModelConfigError",
    "ModelConfig",
    "Policy",
    "build_model",
    "load_checkpoint",
    "parameter_count",
    "save_checkpoint",
]
