"""Where the policy's training randomness comes from: one generator for a batch, or one per sample.

A batch's random draws (augmentation windows and jitter, diffusion noise and timesteps) are taken either from one
``torch.Generator`` for the whole batch, or from a sequence of generators, one per sample, each drawing that
sample's rows (rows are grouped by sample: a draw of ``n`` rows for ``B`` samples gives each sample ``n // B``
consecutive rows). With one generator per sample, a sample's draws do not depend on which other samples share its
batch, so training on two processes with batches of ``B`` draws exactly what one process with the global batch of
``2B`` draws: what makes multi-process (and multi-node) training the same computation as a single process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

#: one generator for the batch, one per sample, or None (torch's global generator)
Randomness = torch.Generator | Sequence[torch.Generator] | None


def seeded(seed: int, *stream: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A generator that is a function of ``(seed, *stream)`` only (NumPy's SeedSequence mixes them)."""
    s = int(np.random.SeedSequence([seed, *stream]).generate_state(1, dtype=np.uint64)[0])
    return torch.Generator(device=device).manual_seed(s)


def _per_sample(n: int, gens: Sequence[torch.Generator], draw: Callable[[int, torch.Generator], Tensor]) -> Tensor:
    if n % len(gens):
        raise ValueError(f"{n} rows are not a whole number per sample for {len(gens)} per-sample generators")
    k = n // len(gens)
    return torch.cat([draw(k, g) for g in gens])


def _device_of(gen: Randomness) -> torch.device:
    if gen is None:
        return torch.device("cpu")
    first = gen if isinstance(gen, torch.Generator) else gen[0]
    return first.device


def rand(n: int, gen: Randomness, device: torch.device) -> Tensor:
    """``n`` uniforms in [0, 1), drawn on the generators' device, on ``device``."""
    gd = _device_of(gen)
    if gen is None or isinstance(gen, torch.Generator):
        return torch.rand(n, generator=gen, device=gd).to(device)
    return _per_sample(n, gen, lambda k, g: torch.rand(k, generator=g, device=gd)).to(device)


def randn(shape: Sequence[int], gen: Randomness, device: torch.device) -> Tensor:
    """Standard normals of ``shape`` (rows along the first axis), on ``device``."""
    gd = _device_of(gen)
    if gen is None or isinstance(gen, torch.Generator):
        return torch.randn(tuple(shape), generator=gen, device=gd).to(device)
    rest = tuple(shape[1:])
    return _per_sample(shape[0], gen, lambda k, g: torch.randn((k, *rest), generator=g, device=gd)).to(device)


def randint(high: int, n: int, gen: Randomness, device: torch.device) -> Tensor:
    """``n`` integers in [0, high), on ``device``."""
    gd = _device_of(gen)
    if gen is None or isinstance(gen, torch.Generator):
        return torch.randint(0, high, (n,), generator=gen, device=gd).to(device)
    return _per_sample(n, gen, lambda k, g: torch.randint(0, high, (k,), generator=g, device=gd)).to(device)
