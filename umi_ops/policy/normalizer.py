"""Per-dimension normalization of the policy's low-dimensional observation and action vectors.

As UMI (diffusion_policy's ``LinearNormalizer``): positions and gripper widths are mapped
linearly from their fitted [min, max] to [-1, 1]; a dimension whose range is below
``range_eps`` (a constant) gets scale 1 and is shifted so that its value maps to 0; 6D
rotation dimensions pass unchanged (identity). Statistics are pooled over every sample and
time step (UMI's default, not temporally independent). Images are not normalized here:
:func:`images_to_float` maps uint8 to [0, 1] and the vision encoder does the rest.

The fitted statistics are torch buffers (``lowdim_scale``, ``lowdim_offset``, ``lowdim_min``,
``lowdim_max``, and the same for ``action``), so :meth:`Normalizer.state_dict` is a flat dict
of tensors that goes into a safetensors file and :meth:`Normalizer.from_state_dict` restores it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from umi_ops.policy.representation import LowdimLayout

__all__ = ["NORMALIZED_KEYS", "Normalizer", "RangeFitter", "fit_normalizer", "images_to_float"]

NormKey = Literal["lowdim", "action"]
NORMALIZED_KEYS: tuple[NormKey, ...] = ("lowdim", "action")
_FIELDS = ("scale", "offset", "min", "max")
_LAYOUT_KEY: dict[NormKey, Literal["obs", "action"]] = {"lowdim": "obs", "action": "action"}


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (any shape) -> float32 in [0, 1]."""
    if images.dtype != torch.uint8:
        raise ValueError(f"images must be uint8, got {images.dtype}")
    return images.float() / 255.0


class Normalizer(torch.nn.Module):
    """``normalize(key, x) = x * scale + offset`` per last-axis dimension, ``key`` in ``("lowdim", "action")``.

    Build with :meth:`from_range` (or :class:`RangeFitter`, or :meth:`from_state_dict`); it is a
    module so that ``.to(device)`` moves it and a model may hold it as a submodule."""

    lowdim_scale: torch.Tensor
    lowdim_offset: torch.Tensor
    lowdim_min: torch.Tensor
    lowdim_max: torch.Tensor
    action_scale: torch.Tensor
    action_offset: torch.Tensor
    action_min: torch.Tensor
    action_max: torch.Tensor

    def __init__(self, params: Mapping[str, torch.Tensor]) -> None:
        super().__init__()
        for key in NORMALIZED_KEYS:
            dims = set()
            for field in _FIELDS:
                name = f"{key}_{field}"
                if name not in params:
                    raise ValueError(f"normalizer parameters lack {name!r} (have {sorted(params)})")
                t = torch.as_tensor(params[name], dtype=torch.float32).detach().clone()
                if t.ndim != 1:
                    raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
                dims.add(t.shape[0])
                self.register_buffer(name, t.contiguous())
            if len(dims) != 1:
                raise ValueError(f"{key}: scale/offset/min/max differ in size: {sorted(dims)}")

    @classmethod
    def from_range(cls, mins: Mapping[str, NDArray[Any]], maxs: Mapping[str, NDArray[Any]],
                   identity: Mapping[str, NDArray[np.bool_]], range_eps: float = 1e-4) -> Normalizer:
        """From per-dimension ``mins``/``maxs`` and ``identity`` masks (True: pass unchanged), per key."""
        params: dict[str, torch.Tensor] = {}
        for key in NORMALIZED_KEYS:
            lo = np.asarray(mins[key], dtype=np.float64)
            hi = np.asarray(maxs[key], dtype=np.float64)
            ident = np.asarray(identity[key], dtype=bool)
            if not (lo.shape == hi.shape == ident.shape) or lo.ndim != 1:
                raise ValueError(f"{key}: min {lo.shape}, max {hi.shape} and identity {ident.shape} must be equal 1-D")
            if np.any(hi < lo):
                raise ValueError(f"{key}: max < min in dimension(s) {np.flatnonzero(hi < lo).tolist()}")
            rng = hi - lo
            const = rng < range_eps
            scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng))
            offset = np.where(const, -lo, -1.0 - scale * lo)
            scale[ident], offset[ident] = 1.0, 0.0
            for field, v in (("scale", scale), ("offset", offset), ("min", lo), ("max", hi)):
                params[f"{key}_{field}"] = torch.from_numpy(v.astype(np.float32))
        return cls(params)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor]) -> Normalizer:
        """Rebuild from :meth:`state_dict` (e.g. as loaded from safetensors); keys may carry a ``prefix.``."""
        params: dict[str, torch.Tensor] = {}
        for name, t in state.items():
            params[name.rsplit(".", 1)[-1]] = t
        return cls(params)

    def dim(self, key: NormKey) -> int:
        return int(self._param(key, "scale").shape[0])

    def _param(self, key: str, field: str) -> torch.Tensor:
        if key not in NORMALIZED_KEYS:
            raise KeyError(f"no normalizer for {key!r}; have {NORMALIZED_KEYS}")
        t = getattr(self, f"{key}_{field}")
        assert isinstance(t, torch.Tensor)
        return t

    def _affine(self, key: NormKey, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        scale = self._param(key, "scale")
        if x.shape[-1] != scale.shape[0]:
            raise ValueError(f"{key}: last dimension {x.shape[-1]} != fitted size {scale.shape[0]}")
        offset = self._param(key, "offset")
        return scale.to(device=x.device, dtype=x.dtype), offset.to(device=x.device, dtype=x.dtype)

    def normalize(self, key: NormKey, x: torch.Tensor) -> torch.Tensor:
        """(..., D) in data units -> (..., D) normalized."""
        scale, offset = self._affine(key, x)
        return x * scale + offset

    def unnormalize(self, key: NormKey, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        scale, offset = self._affine(key, x)
        return (x - offset) / scale

    def normalize_batch(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A :class:`~umi_ops.policy.data.PolicyDataset` batch -> ``images`` float [0, 1], ``lowdim`` and
        ``action`` normalized; other entries pass through."""
        out = dict(batch)
        if "images" in batch:
            out["images"] = images_to_float(batch["images"])
        for key in NORMALIZED_KEYS:
            if key in batch:
                out[key] = self.normalize(key, batch[key])
        return out


class RangeFitter:
    """Streaming per-dimension min/max of ``lowdim`` (..., obs_dim) and ``action`` (..., action_dim) arrays.

    ``update`` with each batch (numpy or torch; every leading axis is pooled), then ``normalizer()``."""

    def __init__(self, layout: LowdimLayout, range_eps: float = 1e-4) -> None:
        self.layout = layout
        self.range_eps = range_eps
        self.dims: dict[str, int] = {"lowdim": layout.obs_dim, "action": layout.action_dim}
        self.mins: dict[str, NDArray[np.float64]] = {k: np.full(d, np.inf) for k, d in self.dims.items()}
        self.maxs: dict[str, NDArray[np.float64]] = {k: np.full(d, -np.inf) for k, d in self.dims.items()}
        self.count = 0

    def update(self, batch: Mapping[str, Any]) -> None:
        n = None
        for key in NORMALIZED_KEYS:
            if key not in batch:
                continue
            x = batch[key]
            arr = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
            arr = arr.astype(np.float64).reshape(-1, arr.shape[-1])
            if arr.shape[1] != self.dims[key]:
                raise ValueError(f"{key}: last dimension {arr.shape[1]} != layout's {self.dims[key]}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key}: non-finite values in the data")
            if len(arr):
                self.mins[key] = np.minimum(self.mins[key], arr.min(axis=0))
                self.maxs[key] = np.maximum(self.maxs[key], arr.max(axis=0))
            n = len(arr)
        self.count += n or 0

    def normalizer(self) -> Normalizer:
        if not np.all(np.isfinite(self.mins["lowdim"])) or not np.all(np.isfinite(self.mins["action"])):
            raise ValueError("the normalizer saw no data for lowdim and action")
        identity: dict[str, NDArray[np.bool_]] = {
            k: np.array([kind == "rot6d" for kind in self.layout.kinds(_LAYOUT_KEY[k])], dtype=bool)
            for k in NORMALIZED_KEYS}
        return Normalizer.from_range(self.mins, self.maxs, identity, self.range_eps)


def fit_normalizer(batches: Iterable[Mapping[str, Any]], layout: LowdimLayout, range_eps: float = 1e-4) -> Normalizer:
    """One streaming pass over ``batches`` (dicts with ``lowdim`` and ``action``) -> a fitted :class:`Normalizer`."""
    fitter = RangeFitter(layout, range_eps)
    for b in batches:
        fitter.update(b)
    return fitter.normalizer()
