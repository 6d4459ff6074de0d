"""Image encoders for the policy: a GroupNorm ResNet-18 trained from scratch, an optional CLIP ViT-B/16.

Both take float images in [0, 1], shape ``(N, 3, H, W)``, and return one feature vector per
image, ``(N, out_dim)``. :class:`ImageAugment` is the paper's augmentation (random crop 0.95,
rotation +-5 deg, colour jitter 0.3/0.4/0.5/0.08), done on the batch in torch: random in train
mode, a fixed centre crop of the same size in eval mode. Written in torch because torchvision is
not available; the ResNet follows torchvision's ``resnet18`` with every BatchNorm replaced by
``GroupNorm(channels // 16)``, as Diffusion Policy does for from-scratch encoders.

Pretrained weights are read only from a local file the user names (``safetensors`` with the
Hugging Face ``CLIPVisionModel`` / ``CLIPModel`` key names); nothing is downloaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from umi_ops.policy.rng import Randomness, rand

__all__ = [
    "CLIP_MEAN",
    "CLIP_STD",
    "ClipVisionConfig",
    "ClipVisionEncoder",
    "ImageAugment",
    "ResNet18GN",
    "SpatialSoftmax",
    "load_clip_vision_weights",
    "load_encoder_weights",
]

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _uniform(n: int, lo: float, hi: float, generator: Randomness, device: torch.device) -> Tensor:
    return lo + (hi - lo) * rand(n, generator, device)


def _rgb_to_hsv(rgb: Tensor) -> Tensor:
    """(N, 3, H, W) RGB in [0, 1] -> HSV, hue in [0, 1)."""
    r, g, b = rgb.unbind(1)
    maxc, _ = rgb.max(1)
    minc, _ = rgb.min(1)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    s = torch.where(maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc))
    return torch.stack([h, s, maxc], 1)


def _hsv_to_rgb(hsv: Tensor) -> Tensor:
    h, s, v = hsv.unbind(1)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.long() % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r = torch.stack([v, q, p, p, t, v], 1).gather(1, i.unsqueeze(1))
    g = torch.stack([t, v, v, q, p, p], 1).gather(1, i.unsqueeze(1))
    b = torch.stack([p, p, t, v, v, q], 1).gather(1, i.unsqueeze(1))
    return torch.cat([r, g, b], 1)


def _gray(x: Tensor) -> Tensor:
    """(N, 3, H, W) -> (N, 1, H, W) luma (ITU-R 601, as torchvision's rgb_to_grayscale)."""
    return (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)


class ImageAugment(nn.Module):
    """Crop (a ``crop_ratio`` window), rotate and colour-jitter a batch of images.

    Input ``(N, 3, H, W)`` float in [0, 1]; output the same shape: the crop window is resampled
    back to ``H x W`` in the same ``grid_sample`` that rotates it. In train mode each image gets its
    own random window offset, rotation in ``[-rotation_deg, rotation_deg]`` and jitter factors
    (brightness, contrast, saturation in ``[1 - j, 1 + j]``, hue shift in ``[-j, j]``, applied in that
    order); in eval mode the centred window, no rotation and no jitter. Randomness comes only from
    ``generator``: one for the batch, or one per sample (:mod:`umi_ops.policy.rng`; torch's global generator
    when ``None``).
    """

    def __init__(
        self,
        crop_ratio: float = 0.95,
        rotation_deg: float = 5.0,
        color_jitter: tuple[float, float, float, float] = (0.3, 0.4, 0.5, 0.08),
    ) -> None:
        super().__init__()
        if not 0.0 < crop_ratio <= 1.0:
            raise ValueError(f"crop_ratio must be in (0, 1], got {crop_ratio}")
        if rotation_deg < 0:
            raise ValueError(f"rotation_deg must be >= 0, got {rotation_deg}")
        if len(color_jitter) != 4 or any(j < 0 for j in color_jitter) or color_jitter[3] > 0.5:
            raise ValueError(f"color_jitter must be 4 values >= 0 with hue <= 0.5, got {color_jitter}")
        self.crop_ratio = crop_ratio
        self.rotation_deg = rotation_deg
        self.color_jitter = tuple(color_jitter)

    def forward(self, x: Tensor, generator: Randomness = None) -> Tensor:
        n, dev = x.shape[0], x.device
        s = self.crop_ratio
        if self.training:
            # window centre offset in normalized coordinates ([-1, 1] spans the image)
            tx = _uniform(n, -(1 - s), 1 - s, generator, dev)
            ty = _uniform(n, -(1 - s), 1 - s, generator, dev)
            ang = _uniform(n, -self.rotation_deg, self.rotation_deg, generator, dev) * (math.pi / 180.0)
        else:
            tx = ty = ang = torch.zeros(n, device=dev)
        if s < 1.0 or self.training:
            cos, sin = torch.cos(ang) * s, torch.sin(ang) * s
            theta = torch.stack([torch.stack([cos, -sin, tx], 1), torch.stack([sin, cos, ty], 1)], 1)
            grid = F.affine_grid(theta.to(x.dtype), list(x.shape), align_corners=False)
            x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
        if not self.training:
            return x
        jb, jc, js, jh = self.color_jitter
        shape = (n, 1, 1, 1)
        if jb > 0:
            x = (x * _uniform(n, max(0.0, 1 - jb), 1 + jb, generator, dev).view(shape)).clamp(0, 1)
        if jc > 0:
            mean = _gray(x).mean(dim=(1, 2, 3), keepdim=True)
            f = _uniform(n, max(0.0, 1 - jc), 1 + jc, generator, dev).view(shape)
            x = (f * x + (1 - f) * mean).clamp(0, 1)
        if js > 0:
            f = _uniform(n, max(0.0, 1 - js), 1 + js, generator, dev).view(shape)
            x = (f * x + (1 - f) * _gray(x)).clamp(0, 1)
        if jh > 0:
            hsv = _rgb_to_hsv(x)
            shift = _uniform(n, -jh, jh, generator, dev).view(n, 1, 1)
            hsv = torch.stack([(hsv[:, 0] + shift) % 1.0, hsv[:, 1], hsv[:, 2]], 1)
            x = _hsv_to_rgb(hsv).clamp(0, 1)
        return x


class SpatialSoftmax(nn.Module):
    """Feature map (N, C, h, w) -> expected 2-D keypoint positions (N, 2 * num_kp), robomimic style."""

    def __init__(self, in_channels: int, num_kp: int = 32) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, num_kp, kernel_size=1)
        self.num_kp = num_kp

    def forward(self, x: Tensor) -> Tensor:
        n, _, h, w = x.shape
        logits = self.conv(x).flatten(2)  # (N, K, h*w)
        attn = torch.softmax(logits, dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * gx.reshape(1, 1, -1)).sum(-1)
        ey = (attn * gy.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], -1).reshape(n, 2 * self.num_kp)


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class _BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _gn(cout)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.down(x))


class ResNet18GN(nn.Module):
    """ResNet-18 (2-2-2-2 basic blocks) with GroupNorm; stage widths ``width * (1, 2, 4, 8)``.

    ``width=64`` is torchvision's resnet18 (11.2 M parameters without the fc layer). The head is a
    global average pool (``out_dim = 8 * width``) or a spatial softmax over ``num_kp`` keypoints
    (``out_dim = 2 * num_kp``). Input is normalized with mean/std 0.5 (from-scratch training).
    """

    def __init__(self, width: int = 64, pool: str = "avg", num_kp: int = 32) -> None:
        super().__init__()
        if width < 16 or width % 16:
            raise ValueError(f"width must be a multiple of 16 (GroupNorm of channels // 16), got {width}")
        if pool not in ("avg", "spatial_softmax"):
            raise ValueError(f"pool must be 'avg' or 'spatial_softmax', got {pool!r}")
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False), _gn(width), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)
        )
        widths = [width, 2 * width, 4 * width, 8 * width]
        layers: list[nn.Module] = []
        cin = width
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(_BasicBlock(cin, w, stride), _BasicBlock(w, w, 1)))
            cin = w
        self.layers = nn.Sequential(*layers)
        self.pool: nn.Module
        if pool == "avg":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(1))
            self.out_dim = widths[-1]
        else:
            self.pool = SpatialSoftmax(widths[-1], num_kp)
            self.out_dim = 2 * num_kp
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, out_dim)."""
        x = (x - 0.5) / 0.5
        return self.pool(self.layers(self.stem(x)))


@dataclass(frozen=True)
class ClipVisionConfig:
    """CLIP vision tower shape; defaults are ViT-B/16 (openai/clip-vit-base-patch16)."""

    image_size: int = 224
    patch_size: int = 16
    width: int = 768
    layers: int = 12
    heads: int = 12
    mlp_ratio: int = 4

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ValueError(f"width must be divisible by heads, got {self.width} and {self.heads}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size must be a multiple of patch_size, got {self.image_size}, {self.patch_size}")


class _ClipEmbeddings(nn.Module):
    def __init__(self, cfg: ClipVisionConfig) -> None:
        super().__init__()
        self.class_embedding = nn.Parameter(torch.randn(cfg.width) * 0.02)
        self.patch_embedding = nn.Conv2d(3, cfg.width, cfg.patch_size, cfg.patch_size, bias=False)
        n_pos = (cfg.image_size // cfg.patch_size) ** 2 + 1
        self.position_embedding = nn.Embedding(n_pos, cfg.width)
        nn.init.normal_(self.position_embedding.weight, std=0.02)
        self.grid = cfg.image_size // cfg.patch_size

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_embedding(x)  # (N, D, gh, gw)
        n, d, gh, gw = p.shape
        tokens = torch.cat([self.class_embedding.view(1, 1, d).expand(n, 1, d), p.flatten(2).transpose(1, 2)], 1)
        pos = self.position_embedding.weight
        if (gh, gw) != (self.grid, self.grid):  # other image sizes: bicubic resample of the patch positions
            grid = pos[1:].reshape(1, self.grid, self.grid, d).permute(0, 3, 1, 2)
            grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
            pos = torch.cat([pos[:1], grid.permute(0, 2, 3, 1).reshape(gh * gw, d)], 0)
        return tokens + pos.unsqueeze(0)


class _ClipAttention(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(width, width)
        self.k_proj = nn.Linear(width, width)
        self.v_proj = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        n, t, d = x.shape

        def split(y: Tensor) -> Tensor:
            return y.view(n, t, self.heads, d // self.heads).transpose(1, 2)

        y = F.scaled_dot_product_attention(split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x)))
        return self.out_proj(y.transpose(1, 2).reshape(n, t, d))


class _ClipMLP(nn.Module):
    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x: Tensor) -> Tensor:
        x = self.fc1(x)
        return self.fc2(x * torch.sigmoid(1.702 * x))  # quick_gelu, as CLIP was trained


class _ClipLayer(nn.Module):
    def __init__(self, cfg: ClipVisionConfig) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.width, eps=1e-5)
        self.self_attn = _ClipAttention(cfg.width, cfg.heads)
        self.layer_norm2 = nn.LayerNorm(cfg.width, eps=1e-5)
        self.mlp = _ClipMLP(cfg.width, cfg.mlp_ratio * cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class _ClipEncoder(nn.Module):
    def __init__(self, cfg: ClipVisionConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList([_ClipLayer(cfg) for _ in range(cfg.layers)])

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x)
        return x


class ClipVisionEncoder(nn.Module):
    """CLIP vision transformer; the feature is the class token after the final LayerNorm (``width``).

    Parameter names follow Hugging Face's ``CLIPVisionModel.vision_model`` (``embeddings.*``,
    ``pre_layrnorm``, ``encoder.layers.{i}.*``, ``post_layernorm``) so its safetensors load as they are.
    """

    def __init__(self, cfg: ClipVisionConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ClipVisionConfig()
        self.cfg = cfg
        self.embeddings = _ClipEmbeddings(cfg)
        self.pre_layrnorm = nn.LayerNorm(cfg.width, eps=1e-5)
        self.encoder = _ClipEncoder(cfg)
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=1e-5)
        self.out_dim = cfg.width
        self.mean: Tensor
        self.std: Tensor
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, width)."""
        x = (x - self.mean) / self.std
        h = self.encoder(self.pre_layrnorm(self.embeddings(x)))
        return self.post_layernorm(h[:, 0])


def _read_weights(path: str | Path) -> tuple[Path, dict[str, Tensor]]:
    from safetensors.torch import load_file

    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(
            f"pretrained encoder weights not found: {p} (give a local .safetensors file, e.g. "
            "openai/clip-vit-base-patch16's model.safetensors for clip_vit_b16; nothing is downloaded)"
        )
    if p.suffix != ".safetensors":
        raise ValueError(f"pretrained encoder weights must be a .safetensors file, got {p.name}")
    return p, load_file(str(p))


def _load_matching(encoder: nn.Module, state: dict[str, Tensor], name: str) -> None:
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    if missing:
        raise ValueError(f"{name} lacks {len(missing)} encoder tensor(s), e.g. {missing[:3]}")
    bad = [k for k in own if tuple(state[k].shape) != tuple(own[k].shape)]
    if bad:
        k = bad[0]
        raise ValueError(
            f"{name} does not match the encoder: {k} is {tuple(state[k].shape)}, expected {tuple(own[k].shape)}"
        )
    encoder.load_state_dict({k: state[k].to(own[k].dtype) for k in own})


def load_clip_vision_weights(encoder: ClipVisionEncoder, path: str | Path) -> None:
    """Load a local CLIP vision checkpoint (``.safetensors``) into ``encoder``, in place.

    Accepts the key names of Hugging Face ``CLIPVisionModel`` or ``CLIPModel`` files (prefix
    ``vision_model.``; text-tower and projection keys are ignored) or of this module directly.
    Raises ``FileNotFoundError`` naming the path when the file is missing, ``ValueError`` when it
    is not safetensors or its tensors do not match the encoder's shape.
    """
    p, raw = _read_weights(path)
    prefix = "vision_model."
    if any(k.startswith(prefix) for k in raw):
        state = {k[len(prefix) :]: v for k, v in raw.items() if k.startswith(prefix)}
    else:
        state = dict(raw)
    state.pop("embeddings.position_ids", None)
    _load_matching(encoder, state, p.name)


def load_encoder_weights(encoder: nn.Module, path: str | Path) -> None:
    """Load local pretrained weights into an image encoder: CLIP key names for :class:`ClipVisionEncoder`,
    this module's own names (as ``encoder.state_dict()`` saved with safetensors) for :class:`ResNet18GN`."""
    if isinstance(encoder, ClipVisionEncoder):
        load_clip_vision_weights(encoder, path)
        return
    p, raw = _read_weights(path)
    _load_matching(encoder, raw, p.name)
