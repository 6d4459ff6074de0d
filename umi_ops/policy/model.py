"""Diffusion Policy (Chi et al. 2023) as UMI trains it: per-camera image encoders, a proprioception
encoder, and a 1-D conditional U-Net predicting the noise of the action sequence.

Batch contract (un-normalized, as :class:`umi_ops.policy.data.PolicyDataset` yields it)::

    images  uint8 or float in [0, 1]   (B, n_cameras, To, 3, H, W)
    lowdim  float32                    (B, To, lowdim_dim)
    action  float32                    (B, Ta, action_dim)   (training only)

The model holds the :class:`~umi_ops.policy.normalizer.Normalizer`: :meth:`DiffusionPolicy.compute_loss`
and :meth:`DiffusionPolicy.predict_action` take raw tensors, normalize ``lowdim`` and ``action`` to
[-1, 1] inside, and :meth:`~DiffusionPolicy.predict_action` un-normalizes what it returns. Training
noise comes from ``diffusers.DDPMScheduler`` (50 steps, ``squaredcos_cap_v2``, epsilon prediction),
inference from ``diffusers.DDIMScheduler`` (16 steps, deterministic: eta = 0), as UMI's config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from torch import Tensor, nn

from umi_ops.policy.normalizer import Normalizer
from umi_ops.policy.rng import Randomness, randint, randn
from umi_ops.policy.unet import ConditionalUnet1D
from umi_ops.policy.vision import ClipVisionEncoder, ImageAugment, ResNet18GN, load_encoder_weights

__all__ = ["ENCODERS", "PRESETS", "DiffusionPolicy", "PolicyConfig", "policy_config"]

ENCODERS = ("resnet18_gn", "clip_vit_b16")


@dataclass
class PolicyConfig:
    """Architecture and diffusion settings. Defaults are UMI's (``paper`` preset), see :data:`PRESETS`.

    ``action_dim`` / ``lowdim_dim`` come from the dataset layout (10 / 16 per gripper); ``action_repr``
    and ``n_robots`` are recorded for whoever turns predicted actions into robot poses.
    ``encoder_weights`` is a local ``.safetensors`` file of pretrained encoder weights (CLIP key names
    for ``clip_vit_b16``, e.g. openai/clip-vit-base-patch16; ``ResNet18GN`` names for ``resnet18_gn``),
    loaded into every camera's encoder; the encoders then train at ``encoder_lr_scale`` (paper: 0.1)
    times the base learning rate.
    """

    action_dim: int
    lowdim_dim: int
    n_cameras: int = 1
    n_robots: int = 1
    action_repr: str = "relative"
    obs_horizon: int = 2
    action_horizon: int = 16
    n_action_steps: int = 8
    image_size: int = 224
    encoder: str = "resnet18_gn"
    encoder_width: int = 64  # ResNet stage widths width * (1, 2, 4, 8); 64 = ResNet-18
    encoder_pool: str = "avg"  # "avg" (global average) or "spatial_softmax"
    encoder_num_kp: int = 32  # spatial-softmax keypoints
    encoder_weights: str | None = None
    encoder_lr_scale: float = 0.1
    lowdim_embed_dim: int = 64  # per-step proprioception MLP width; 0 = raw (normalized) values
    unet_channels: tuple[int, ...] = (256, 512, 1024)
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 50
    num_inference_steps: int = 16
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    # Noisy copies of each sample's action per training step, each with its own timestep and noise, all
    # conditioned on one encoding of the observation: more denoising targets per (costly) image encoding.
    noise_samples: int = 1
    crop_ratio: float = 0.95
    rotation_deg: float = 5.0
    color_jitter: tuple[float, float, float, float] = (0.3, 0.4, 0.5, 0.08)

    def __post_init__(self) -> None:
        self.unet_channels = tuple(int(c) for c in self.unet_channels)
        self.color_jitter = tuple(float(j) for j in self.color_jitter)  # type: ignore[assignment]
        for name in ("action_dim", "lowdim_dim", "n_cameras", "n_robots", "obs_horizon", "action_horizon",
                     "n_action_steps", "image_size", "num_train_timesteps", "num_inference_steps", "noise_samples"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if self.n_action_steps > self.action_horizon:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be <= action_horizon ({self.action_horizon})")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps ({self.num_inference_steps}) must be <= num_train_timesteps ({self.num_train_timesteps})"
            )
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if not 0.0 < self.encoder_lr_scale <= 1.0:
            raise ValueError(f"encoder_lr_scale must be in (0, 1], got {self.encoder_lr_scale}")
        if self.lowdim_embed_dim < 0:
            raise ValueError(f"lowdim_embed_dim must be >= 0, got {self.lowdim_embed_dim}")
        levels = len(self.unet_channels)
        if self.action_horizon % (2 ** (levels - 1)):
            raise ValueError(
                f"action_horizon ({self.action_horizon}) must be divisible by 2 ** (levels - 1) = {2 ** (levels - 1)} "
                f"for U-Net channels {self.unet_channels}"
            )

    @property
    def pretrained_encoder(self) -> bool:
        return self.encoder_weights is not None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["unet_channels"] = list(self.unet_channels)
        d["color_jitter"] = list(self.color_jitter)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown policy config field(s) {unknown}; expected some of {sorted(known)}")
        d = dict(d)
        for k in ("unet_channels", "color_jitter"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class _Preset:
    encoder_width: int
    encoder_pool: str
    lowdim_embed_dim: int
    unet_channels: tuple[int, ...]
    step_embed_dim: int
    extra: dict[str, Any] = field(default_factory=dict)


#: ``paper``: ResNet-18 (width 64, 512-d average-pooled features), U-Net 256/512/1024, step embedding 128
#: (UMI's U-Net; UMI's encoder is a CLIP ViT-B/16, available as ``encoder="clip_vit_b16"``).
#: ``small``: ResNet-18 layout at width 32 (256-d features), U-Net 64/128/256, step embedding 64.
#: ``cpu``: what trains on a 2-core CPU within a session (``make policy``): ResNet-18 layout at width 16
#: with Diffusion Policy's spatial-softmax pooling (32 keypoints: where things are in the image survives the
#: pooling), U-Net 32/64/128, step embedding 32; for 96-128 px images. It predicts the clean action
#: (``prediction_type="sample"``) instead of the noise: within a CPU budget of a few thousand steps an
#: epsilon-predicting model still samples noise (216 mm / 72 deg action error after 1000 steps, three
#: times the demonstrations' spread), while a sample-predicting one degrades towards the conditional mean.
PRESETS: dict[str, _Preset] = {
    "paper": _Preset(64, "avg", 64, (256, 512, 1024), 128),
    "small": _Preset(32, "avg", 32, (64, 128, 256), 64),
    "cpu": _Preset(16, "spatial_softmax", 32, (32, 64, 128), 32, {"prediction_type": "sample"}),
}


def policy_config(preset: str, action_dim: int, lowdim_dim: int, **overrides: Any) -> PolicyConfig:
    """A :class:`PolicyConfig` from a preset name (``small``, ``paper``) and field overrides."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    p = PRESETS[preset]
    base: dict[str, Any] = {
        "encoder_width": p.encoder_width,
        "encoder_pool": p.encoder_pool,
        "lowdim_embed_dim": p.lowdim_embed_dim,
        "unet_channels": p.unet_channels,
        "step_embed_dim": p.step_embed_dim,
        **p.extra,
    }
    base.update(overrides)
    return PolicyConfig(action_dim=action_dim, lowdim_dim=lowdim_dim, **base)


def _make_encoder(cfg: PolicyConfig) -> nn.Module:
    enc: nn.Module
    if cfg.encoder == "resnet18_gn":
        enc = ResNet18GN(cfg.encoder_width, cfg.encoder_pool, cfg.encoder_num_kp)
    else:
        enc = ClipVisionEncoder()
    if cfg.encoder_weights is not None:
        load_encoder_weights(enc, cfg.encoder_weights)
    return enc


def _out_dim(encoder: nn.Module) -> int:
    if isinstance(encoder, (ResNet18GN, ClipVisionEncoder)):
        return encoder.out_dim
    raise TypeError(f"unknown encoder type {type(encoder).__name__}")


def _images_to_float(images: Tensor) -> Tensor:
    """uint8 (0..255) or float (already in [0, 1]) -> float32 in [0, 1]."""
    return images.float() / 255.0 if images.dtype == torch.uint8 else images.float()


class DiffusionPolicy(nn.Module):
    """Observation encoder + conditional U-Net + DDPM/DDIM schedulers.

    The normalizer is a submodule: its statistics are buffers (``normalizer.*``) in ``state_dict()``.
    Training and inference need it.
    """

    def __init__(self, config: PolicyConfig, normalizer: Normalizer) -> None:
        super().__init__()
        if config.encoder_weights is not None and not Path(config.encoder_weights).expanduser().is_file():
            raise FileNotFoundError(
                f"pretrained encoder weights not found: {config.encoder_weights} (a local .safetensors "
                "file; nothing is downloaded)"
            )
        self.config = config
        self.normalizer = normalizer
        self._check_normalizer()
        cfg = config
        self.augment = ImageAugment(cfg.crop_ratio, cfg.rotation_deg, cfg.color_jitter)
        encoders = [_make_encoder(cfg) for _ in range(cfg.n_cameras)]
        feat_dim = _out_dim(encoders[0])
        self.encoders = nn.ModuleList(encoders)
        self.lowdim_encoder: nn.Module
        if cfg.lowdim_embed_dim > 0:
            e = cfg.lowdim_embed_dim
            self.lowdim_encoder = nn.Sequential(nn.Linear(cfg.lowdim_dim, e), nn.Mish(), nn.Linear(e, e))
            low_dim = e
        else:
            self.lowdim_encoder = nn.Identity()
            low_dim = cfg.lowdim_dim
        self.cond_dim = cfg.obs_horizon * (cfg.n_cameras * feat_dim + low_dim)
        self.unet = ConditionalUnet1D(
            cfg.action_dim, self.cond_dim, cfg.unet_channels, cfg.step_embed_dim, cfg.kernel_size, cfg.n_groups
        )
        sched: dict[str, Any] = {
            "num_train_timesteps": cfg.num_train_timesteps,
            "beta_start": cfg.beta_start,
            "beta_end": cfg.beta_end,
            "beta_schedule": cfg.beta_schedule,
            "clip_sample": cfg.clip_sample,
            "prediction_type": cfg.prediction_type,
        }
        self.noise_scheduler = DDPMScheduler(**sched)
        self.inference_scheduler = DDIMScheduler(**sched, set_alpha_to_one=True, steps_offset=0)

    # ------------------------------------------------------------------ parameters

    def encoder_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.encoders.parameters() if p.requires_grad]

    def param_groups(self, lr: float, weight_decay: float) -> list[dict[str, Any]]:
        """AdamW parameter groups: a pretrained encoder at ``encoder_lr_scale * lr``, the rest at ``lr``."""
        enc = {id(p) for p in self.encoder_parameters()}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in enc]
        scale = self.config.encoder_lr_scale if self.config.pretrained_encoder else 1.0
        return [
            {"params": rest, "lr": lr, "weight_decay": weight_decay, "name": "policy"},
            {"params": self.encoder_parameters(), "lr": lr * scale, "weight_decay": weight_decay, "name": "encoder"},
        ]

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------ pieces

    def _check_normalizer(self) -> None:
        c = self.config
        n = self.normalizer
        if n.dim("lowdim") != c.lowdim_dim or n.dim("action") != c.action_dim:
            raise ValueError(
                f"normalizer is fitted for lowdim {n.dim('lowdim')} / action {n.dim('action')} dims, "
                f"the policy expects {c.lowdim_dim} / {c.action_dim}"
            )

    def _check_obs(self, images: Tensor, lowdim: Tensor) -> None:
        c = self.config
        exp_img = (c.n_cameras, c.obs_horizon, 3)
        if images.ndim != 6 or tuple(images.shape[1:4]) != exp_img:
            raise ValueError(f"images must be (B, {c.n_cameras}, {c.obs_horizon}, 3, H, W), got {tuple(images.shape)}")
        if lowdim.ndim != 3 or tuple(lowdim.shape[1:]) != (c.obs_horizon, c.lowdim_dim):
            raise ValueError(f"lowdim must be (B, {c.obs_horizon}, {c.lowdim_dim}), got {tuple(lowdim.shape)}")

    def encode_obs(self, images: Tensor, nlowdim: Tensor, generator: Randomness = None) -> Tensor:
        """images (B, n_cams, To, 3, H, W), normalized lowdim (B, To, D) -> conditioning (B, cond_dim).

        Augmentation is random in train mode (from ``generator``) and a centre crop in eval mode.
        """
        b, _, to = images.shape[:3]
        x = _images_to_float(images.to(self.device))
        feats = []
        for cam, enc in enumerate(self.encoders):
            xc = x[:, cam].reshape(b * to, *x.shape[3:])  # (B*To, 3, H, W)
            xc = self.augment(xc, generator)
            feats.append(enc(xc).reshape(b, to, -1))  # (B, To, F)
        low = self.lowdim_encoder(nlowdim.to(self.device).float())  # (B, To, E)
        return torch.cat([*feats, low], dim=-1).reshape(b, -1)

    # ------------------------------------------------------------------ training / inference

    def compute_loss(self, batch: dict[str, Tensor], generator: Randomness = None) -> Tensor:
        """Mean squared error of the predicted noise (or sample) on a raw batch; randomness (augmentation,
        timesteps, noise) from ``generator``: one for the batch or one per sample (:mod:`umi_ops.policy.rng`;
        torch's global generator when None)."""
        norm = self.normalizer
        images, lowdim, action = batch["images"], batch["lowdim"], batch["action"]
        self._check_obs(images, lowdim)
        c = self.config
        if tuple(action.shape[1:]) != (c.action_horizon, c.action_dim):
            raise ValueError(f"action must be (B, {c.action_horizon}, {c.action_dim}), got {tuple(action.shape)}")
        dev = self.device
        nlow = norm.normalize("lowdim", lowdim.to(dev).float())
        naction = norm.normalize("action", action.to(dev).float())  # (B, Ta, Da)
        cond = self.encode_obs(images, nlow, generator)
        if c.noise_samples > 1:  # (B * K, ...): K noisy copies of each action on one observation encoding
            cond = cond.repeat_interleave(c.noise_samples, dim=0)
            naction = naction.repeat_interleave(c.noise_samples, dim=0)
        noise = randn(naction.shape, generator, dev)
        t = randint(c.num_train_timesteps, naction.shape[0], generator, dev)
        noisy = self.noise_scheduler.add_noise(naction, noise, t)  # type: ignore[arg-type]
        pred = self.unet(noisy, t, cond)
        target = noise if c.prediction_type == "epsilon" else naction
        return torch.mean((pred.float() - target) ** 2)

    def forward(self, batch: dict[str, Tensor], generator: Randomness = None) -> Tensor:
        """:meth:`compute_loss` (so DistributedDataParallel's hooks see the training call)."""
        return self.compute_loss(batch, generator)

    @torch.no_grad()
    def predict_action(
        self, obs: dict[str, Tensor], generator: torch.Generator | None = None, num_inference_steps: int | None = None
    ) -> Tensor:
        """Raw observation ``{"images", "lowdim"}`` -> un-normalized actions (B, Ta, action_dim), float32.

        DDIM with ``num_inference_steps`` (config's, 16) deterministic steps from Gaussian noise drawn
        from ``generator``: the same generator seed gives the same actions. Execute the first
        ``config.n_action_steps`` (actions start at the current step). Uses the model's current mode;
        call ``.eval()`` first for the centre crop instead of random augmentation.
        """
        norm = self.normalizer
        images, lowdim = obs["images"], obs["lowdim"]
        self._check_obs(images, lowdim)
        c = self.config
        dev = self.device
        nlow = norm.normalize("lowdim", lowdim.to(dev).float())
        cond = self.encode_obs(images, nlow, generator)
        b = cond.shape[0]
        gdev = generator.device if generator is not None else torch.device("cpu")
        x = torch.randn((b, c.action_horizon, c.action_dim), generator=generator, device=gdev).to(dev)
        sched = self.inference_scheduler
        sched.set_timesteps(num_inference_steps or c.num_inference_steps)
        for t in sched.timesteps:
            out = self.unet(x, t.to(dev), cond)
            x = sched.step(out, int(t), x, generator=generator).prev_sample  # type: ignore[union-attr]
        return norm.unnormalize("action", x.float())
