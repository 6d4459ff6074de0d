"""1-D temporal conditional U-Net: Diffusion Policy's noise predictor (``ConditionalUnet1D``).

The sample is an action sequence ``(B, Ta, action_dim)``, convolved along time. Every residual
block is FiLM-conditioned (per-channel scale and bias) on the diffusion-step embedding
(sinusoidal, then an MLP) concatenated with the observation features ``global_cond``. Each level
but the last halves the time axis, so ``Ta`` must be divisible by ``2 ** (len(channels) - 1)``.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

__all__ = ["ConditionalUnet1D", "SinusoidalPosEmb"]


class SinusoidalPosEmb(nn.Module):
    """Diffusion step ``(B,)`` -> ``(B, dim)`` sin/cos features over log-spaced frequencies."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2), nn.GroupNorm(n_groups, cout), nn.Mish())


class _CondResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = _Conv1dBlock(cin, cout, kernel_size, n_groups)
        self.block2 = _Conv1dBlock(cout, cout, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))  # FiLM: scale and bias
        self.residual: nn.Module = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x (B, cin, T), cond (B, cond_dim) -> (B, cout, T)."""
        y = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, cout, 1) each
        y = self.block2(scale * y + bias)
        return y + self.residual(x)


class _Level(nn.Module):
    """Two conditional residual blocks, then a resampling (down/up by 2, or identity)."""

    def __init__(self, res1: _CondResBlock, res2: _CondResBlock, resample: nn.Module) -> None:
        super().__init__()
        self.res1 = res1
        self.res2 = res2
        self.resample = resample

    def blocks(self, x: Tensor, cond: Tensor) -> Tensor:
        return self.res2(self.res1(x, cond), cond)


def _levels(modules: nn.ModuleList) -> list[_Level]:
    return [m for m in modules if isinstance(m, _Level)]


class ConditionalUnet1D(nn.Module):
    """Noise predictor ``(sample (B, T, input_dim), timestep (B,), global_cond (B, G)) -> (B, T, input_dim)``.

    ``channels`` are the widths per level (Diffusion Policy / UMI: 256, 512, 1024); ``step_embed_dim``
    the diffusion-step embedding size (128); ``kernel_size`` 5 and ``n_groups`` 8 as the paper.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        channels: tuple[int, ...] = (256, 512, 1024),
        step_embed_dim: int = 128,
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        if not channels:
            raise ValueError("channels must name at least one level")
        bad = [c for c in channels if c % n_groups]
        if bad:
            raise ValueError(f"every U-Net channel count must be divisible by n_groups={n_groups}, got {channels}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.n_levels = len(channels)
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [input_dim, *channels]
        pairs = list(itertools.pairwise(dims))

        def block(cin: int, cout: int) -> _CondResBlock:
            return _CondResBlock(cin, cout, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(pairs):
            last = i == len(pairs) - 1
            resample = nn.Conv1d(cout, cout, 3, 2, 1) if not last else nn.Identity()
            self.down.append(_Level(block(cin, cout), block(cout, cout), resample))
        mid = channels[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(pairs[1:]):  # (cout of the deeper level) + skip -> cin
            self.up.append(_Level(block(2 * cout, cin), block(cin, cin), nn.ConvTranspose1d(cin, cin, 4, 2, 1)))
        self.final = nn.Sequential(_Conv1dBlock(channels[0], channels[0], kernel_size, n_groups), nn.Conv1d(channels[0], input_dim, 1))

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        if sample.shape[1] % (2 ** (self.n_levels - 1)):
            raise ValueError(f"horizon {sample.shape[1]} must be divisible by {2 ** (self.n_levels - 1)}")
        x = sample.transpose(1, 2)  # (B, input_dim, T)
        t = timestep.expand(sample.shape[0]) if timestep.ndim == 0 else timestep
        cond = torch.cat([self.step_encoder(t).to(global_cond.dtype), global_cond], dim=-1)
        skips: list[Tensor] = []
        for level in _levels(self.down):
            x = level.blocks(x, cond)
            skips.append(x)
            x = level.resample(x)
        for res in self.mid:
            x = res(x, cond)
        for level in _levels(self.up):
            x = torch.cat([x, skips.pop()], dim=1)
            x = level.resample(level.blocks(x, cond))
        x = self.final(x)
        return x.transpose(1, 2)
