"""The MetaDP policy: model, diffusion, training, inference and checkpoints (PyTorch).

Public API::

    from metadp_deploy.policy import MetaDPPolicy, Observation, Keypose

    policy = MetaDPPolicy.from_checkpoint(path, device="cpu")
    keypose = policy.predict(Observation(rgb, pcd, camera_names), ee_pose, "grasp", "insert the peg")

Modules: ``config`` (typed configs and presets), ``backbones`` / ``encoder`` (CLIP RN50, ResNet-18/50,
small CNN, feature pyramid, 3D lifting), ``language`` (instruction encoders and the embedding cache),
``attention`` (3D rotary attention, FiLM layers), ``model`` (the network and the control module), ``fps``,
``schedule`` / ``sampler`` / ``diffusion`` (noise schedules, DDPM/DDIM, loss and sampling chain),
``rotation`` (6D and xyzw quaternions), ``normalization`` (workspace bounds), ``batch`` (contract checks),
``training`` (the trainer), ``checkpoint``, ``synthetic`` (a synthetic dataset for smoke tests), ``api``.
Quaternions are xyzw (scalar last) at every public boundary.
"""

from metadp_deploy.policy.api import Keypose, MetaDPPolicy, Observation, PolicyOutputError
from metadp_deploy.policy.batch import BatchError
from metadp_deploy.policy.checkpoint import CheckpointError
from metadp_deploy.policy.config import ModelConfig, RunConfig, TrainConfig, load_run_config, preset
from metadp_deploy.policy.language import UnknownInstructionError

__all__ = [
    "BatchError",
    "CheckpointError",
    "Keypose",
    "MetaDPPolicy",
    "ModelConfig",
    "Observation",
    "PolicyOutputError",
    "RunConfig",
    "TrainConfig",
    "UnknownInstructionError",
    "load_run_config",
    "preset",
]
