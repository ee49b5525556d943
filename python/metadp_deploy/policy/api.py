"""The inference API used by the runtime: :class:`Observation` in, :class:`Keypose` out.

Example::

    policy = MetaDPPolicy.from_checkpoint("runs/ur3/latest-or-step-folder", device="cpu")
    kp = policy.predict(obs, ee_pose, "pre-grasp", "insert the peg", seed=0)
    kp.position, kp.quaternion_xyzw, kp.gripper_open

Conventions: metres, world (robot base) frame, quaternions **xyzw** with ``qw >= 0``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from metadp_deploy.observation import ObservationConfig
from metadp_deploy.policy.batch import BatchError, check_images, check_poses, label_indices
from metadp_deploy.policy.checkpoint import load_checkpoint, load_model_state
from metadp_deploy.policy.config import ModelConfig
from metadp_deploy.policy.diffusion import Diffusion
from metadp_deploy.policy.language import InstructionBank
from metadp_deploy.policy.model import MetaDPModel, SampleMode
from metadp_deploy.policy.normalization import Workspace
from metadp_deploy.policy.rotation import matrix_to_quaternion_xyzw, rotation_6d_to_matrix

__all__ = ["MAX_SAMPLES", "Keypose", "MetaDPPolicy", "Observation", "PolicyOutputError"]

#: The most denoising chains :meth:`MetaDPPolicy.predict` runs for one keypose (its ``samples``).
MAX_SAMPLES = 64

logger = logging.getLogger(__name__)


class PolicyOutputError(RuntimeError):
    """The network produced a non-finite keypose; nothing is returned (the runtime may retry or stop)."""


@dataclasses.dataclass(frozen=True)
class Observation:
    """One multi-camera observation.

    Attributes:
        rgb: ``(ncam, 3, H, W)`` float32 in [0, 1].
        pcd: ``(ncam, 3, H, W)`` float32 organized world XYZ (metres), NaN where depth is invalid.
        camera_names: camera of each slot; reordered to the model's order when it is a permutation of it.
        normalized: ``pcd`` is already in the policy's workspace cube [-1, 1]³ (``observation_inputs``
            with ``workspace=`` the policy's bounds, bit-identical to ``Workspace.normalize``).
    """

    rgb: NDArray[np.float32] | torch.Tensor
    pcd: NDArray[np.float32] | torch.Tensor
    camera_names: tuple[str, ...]
    normalized: bool = False


@dataclasses.dataclass(frozen=True)
class Keypose:
    """A predicted next keypose.

    Attributes:
        position: ``(3,)`` float64 metres.
        quaternion_xyzw: ``(4,)`` float64 unit quaternion, ``qw >= 0``.
        gripper_open: True = open.
        open_probability: sigmoid of the openness logit.
        meta_label / instruction: what it was conditioned on.
        steps: denoising steps run; sampler: ``ddpm`` / ``ddim``.
        timings: seconds spent in ``encode`` and ``denoise``.
        samples: keyposes sampled for this one (the consensus of :meth:`MetaDPPolicy.predict`; 1: a single
            sample).
        spread: median distance of the samples' positions from the chosen one, m (0 for one sample).
    """

    position: NDArray[np.float64]
    quaternion_xyzw: NDArray[np.float64]
    gripper_open: bool
    open_probability: float
    meta_label: str
    instruction: str
    steps: int
    sampler: str
    timings: dict[str, float]
    samples: int = 1
    spread: float = 0.0

    @property
    def pose(self) -> NDArray[np.float64]:
        """``(7,)`` ``[x, y, z, qx, qy, qz, qw]``."""
        return np.concatenate([self.position, self.quaternion_xyzw])


class MetaDPPolicy:
    """A MetaDP network ready for inference (see the module docstring).

    Args:
        model: the network (moved to ``device`` and put in eval mode).
        bank: instruction embedding cache (unknown instructions use the config's language encoder).
        device: torch device.
        seed: seed of the policy's own noise generator (used when ``predict`` gets no ``seed``).
        observation: how camera frames become its inputs (the checkpoint's; default: centre crop at the
            model's image size).
    """

    def __init__(
        self,
        model: MetaDPModel,
        bank: InstructionBank,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        observation: ObservationConfig | None = None,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.cfg: ModelConfig = model.cfg
        self.observation: ObservationConfig = observation or ObservationConfig(
            image_size=(int(self.cfg.image_size[0]), int(self.cfg.image_size[1]))
        )
        self.bank = bank
        self.diffusion = Diffusion(self.cfg.diffusion)
        self.workspace = Workspace(self.cfg.workspace_min, self.cfg.workspace_max)
        self._seed = seed
        self._generator = torch.Generator(device="cpu").manual_seed(seed)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu", *, seed: int = 0
    ) -> MetaDPPolicy:
        """Load a checkpoint folder (or a run folder → its latest checkpoint)."""
        ckpt = load_checkpoint(path)
        model = MetaDPModel(ckpt.model_cfg, load_backbone_weights=False)
        load_model_state(model, ckpt.weights, f"{ckpt.path / 'model.safetensors'} against its config.json")
        bank = InstructionBank(ckpt.model_cfg.language, ckpt.instructions)
        logger.info("loaded policy from %s (step %d, %d known instructions)", ckpt.path, ckpt.step, len(bank))
        return cls(model, bank, device=device, seed=seed, observation=ckpt.observation)

    @property
    def meta_labels(self) -> tuple[str, ...]:
        return self.cfg.meta_labels

    def reset(self) -> None:
        """Start a new episode: the policy's noise generator restarts from its seed."""
        self._generator = torch.Generator(device="cpu").manual_seed(self._seed)

    def _observation(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        if not isinstance(obs, Observation):
            raise BatchError(f"observation: expected an Observation, got {type(obs).__name__}")
        names = tuple(obs.camera_names)
        want = self.cfg.camera_names
        if sorted(names) != sorted(want) or len(names) != len(want):
            raise BatchError(
                f"observation.camera_names: the model takes cameras {list(want)}, got {list(names)}"
            )
        rgb: Any = obs.rgb
        pcd: Any = obs.pcd
        if names != want:
            order = [names.index(n) for n in want]
            for name, arr in (("rgb", rgb), ("pcd", pcd)):
                if (
                    not isinstance(arr, np.ndarray | torch.Tensor)
                    or arr.ndim < 1
                    or arr.shape[0] != len(names)
                ):
                    raise BatchError(
                        f"observation.{name}: expected one image per camera ({len(names)}), got "
                        f"{getattr(arr, 'shape', type(arr).__name__)}"
                    )
            rgb, pcd = torch.as_tensor(rgb)[order], torch.as_tensor(pcd)[order]
        return check_images(rgb, pcd, self.cfg, batched=False)

    @torch.inference_mode()
    def predict(
        self,
        observation: Observation,
        ee_pose: NDArray[np.floating] | Sequence[float] | torch.Tensor,
        meta_label: str,
        instruction: str,
        *,
        steps: int | None = None,
        seed: int | None = None,
        sampler: Literal["ddpm", "ddim"] | None = None,
        mode: SampleMode = "cached",
        samples: int = 1,
    ) -> Keypose:
        """Predict the next keypose.

        With ``samples = K > 1`` it runs K denoising chains of the same encoded observation in one batch (K
        initial noise draws) and returns the **consensus**: the sample whose position has the smallest summed
        distance to the others' (the medoid; ties to the lowest index), with that sample's rotation and
        gripper. A chain that lands far from the others (a sample of another mode of the distribution, or
        an outlier) is never chosen unless most of them agree with it.

        Args:
            observation: the current cameras.
            ee_pose: ``(7,)`` current end-effector pose ``[x, y, z, qx, qy, qz, qw]``.
            meta_label: one of :attr:`meta_labels` (the stage that starts at the current keypose).
            instruction: the language goal (cached ones need no language model).
            steps: denoising steps (default: the full DDPM chain, or 10 for DDIM).
            seed: seed of this prediction's noise (default: the policy's generator, see :meth:`reset`).
            sampler: ``ddpm`` (default) or ``ddim``.
            mode: ``cached`` (default, fast), ``uncached`` or ``naive`` (reference paths, same result).
            samples: chains to draw, 1..64 (1: a single sample).

        Raises:
            BatchError: a malformed observation/pose, an unknown meta label.
            UnknownInstructionError: no embedding can be made for the instruction.
            PolicyOutputError: the network produced NaN/inf.
        """
        if type(samples) is not int or not 1 <= samples <= MAX_SAMPLES:
            raise BatchError(f"samples: expected an integer in 1..{MAX_SAMPLES}, got {samples!r}")
        rgb, pcd = self._observation(observation)
        pose = check_poses(
            "ee_pose",
            torch.as_tensor(np.asarray(ee_pose, dtype=np.float32))
            if not isinstance(ee_pose, torch.Tensor)
            else ee_pose,
            batched=False,
        )
        if not isinstance(instruction, str):
            raise BatchError(f"instruction: expected str, got {type(instruction).__name__}")
        meta = label_indices([meta_label], self.cfg).to(self.device)
        lang, lang_mask = self.bank.batch([instruction], self.device)
        dev = self.device
        rgb_b = rgb[None].to(dev)
        pcd_b = (pcd if observation.normalized else self.workspace.normalize(pcd, dim=-3))[None].to(dev)
        ee_b = self.workspace.normalize(pose[:3])[None].to(dev)
        gen = self._generator if seed is None else torch.Generator(device="cpu").manual_seed(seed)
        t0 = time.perf_counter()
        args: tuple[Any, ...] = (rgb_b, pcd_b, lang, lang_mask, ee_b)
        ctx = None if mode == "naive" else self.model.encode(*args)
        if samples > 1:
            meta = meta.expand(samples)
            if ctx is not None:
                # the step-independent keys/values once for the observation, then K views of them
                ctx = (self.model.prepare_cache(ctx) if mode == "cached" else ctx).expand(samples)
            else:
                args = tuple(None if a is None else a.expand(samples, *a.shape[1:]) for a in args)
        t1 = time.perf_counter()
        res = self.diffusion.sample(
            self.model, ctx, meta, generator=gen, sampler=sampler, steps=steps, mode=mode, encode_args=args
        )
        t2 = time.perf_counter()
        out = torch.cat([res.pos, res.rot6d, res.open_logit[:, None]], dim=1)
        if not bool(torch.isfinite(out).all()):
            raise PolicyOutputError(f"the network produced a non-finite keypose {out.flatten().tolist()}")
        positions = self.workspace.denormalize(res.pos.float().cpu()).double().numpy()  # (K, 3)
        dist = np.linalg.norm(positions[:, None] - positions[None], axis=-1)  # (K, K)
        best = int(np.argmin(dist.sum(axis=1)))
        position = positions[best]
        quat = (
            matrix_to_quaternion_xyzw(rotation_6d_to_matrix(res.rot6d[best : best + 1].float().cpu()))[0]
            .double()
            .numpy()
        )
        if not (np.isfinite(position).all() and np.isfinite(quat).all()):
            raise PolicyOutputError("the predicted rotation is degenerate (6D halves parallel)")
        p_open = float(torch.sigmoid(res.open_logit[best].float()))
        kind = sampler or self.cfg.diffusion.sampler
        n = (
            steps
            or self.cfg.diffusion.inference_steps
            or (self.cfg.diffusion.num_steps if kind == "ddpm" else 10)
        )
        return Keypose(
            position=position,
            quaternion_xyzw=quat,
            gripper_open=p_open > 0.5,
            open_probability=p_open,
            meta_label=meta_label,
            instruction=instruction,
            steps=n,
            sampler=kind,
            timings={"encode": t1 - t0, "denoise": t2 - t1},
            samples=samples,
            spread=float(np.median(np.delete(dist[best], best))) if samples > 1 else 0.0,
        )

    def describe(self) -> dict[str, Any]:
        """A short summary (labels, cameras, image size, parameters) for logs."""
        return {
            "meta_labels": list(self.cfg.meta_labels),
            "camera_names": list(self.cfg.camera_names),
            "image_size": list(self.cfg.image_size),
            "parameters": self.model.num_parameters(False),
            "instructions": sorted(self.bank.cache),
        }
