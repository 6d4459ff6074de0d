"""Policy checkpoints: ``safetensors`` weights plus a JSON config, never pickles.

A checkpoint folder::

    model.safetensors   every tensor of DiffusionPolicy.state_dict() (the EMA weights when trained
                        with EMA), the normalizer statistics included as ``normalizer.*``;
                        metadata: format, step
    config.json         {"format", "policy": PolicyConfig fields, "step", ... whatever the
                        trainer adds: "data" (PolicyDataConfig), "train" (TrainConfig), "val"}

Every file is written to a temporary name in the same folder and renamed over the old one, so a
kill mid-write leaves the previous file whole. :func:`load_policy` rebuilds the model from
``config.json`` and loads the weights strictly: the same noise seed then gives bit-identical
predictions to the saved model's.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from umi_ops.artifacts import write_bytes_atomic
from umi_ops.policy.model import DiffusionPolicy, PolicyConfig
from umi_ops.policy.normalizer import Normalizer

__all__ = [
    "CHECKPOINT_FORMAT",
    "CONFIG_FILE",
    "MODEL_FILE",
    "atomic_write_bytes",
    "atomic_write_json",
    "load_policy",
    "read_checkpoint_config",
    "save_checkpoint",
    "save_tensors",
    "tensors_to_bytes",
]

CHECKPOINT_FORMAT = "umi_ops.policy.diffusion/1"
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
_NORM_PREFIX = "normalizer."


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    write_bytes_atomic(Path(path), data)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def tensors_to_bytes(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str] | None = None) -> bytes:
    """safetensors bytes of CPU, contiguous copies of ``tensors`` (no shared storage)."""
    flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    return save_bytes(flat, metadata=dict(metadata) if metadata else None)


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str] | None = None) -> None:
    """Atomically write ``tensors`` as a safetensors file."""
    atomic_write_bytes(path, tensors_to_bytes(tensors, metadata))


def save_checkpoint(
    directory: str | Path,
    model: DiffusionPolicy,
    normalizer: Normalizer | None = None,
    config: PolicyConfig | None = None,
    *,
    step: int = 0,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``config.json`` for ``model`` into ``directory``; returns it.

    ``normalizer`` / ``config`` default to the model's own (pass them only to save other ones, e.g.
    the trainer's EMA copy shares the live model's). ``extra``: JSON-able entries for ``config.json``.
    """
    out = Path(directory)
    normalizer = normalizer if normalizer is not None else model.normalizer
    config = config if config is not None else model.config
    state = {k: v for k, v in model.state_dict().items() if not k.startswith(_NORM_PREFIX)}
    state.update({_NORM_PREFIX + k: v for k, v in normalizer.state_dict().items()})
    meta = {"format": CHECKPOINT_FORMAT, "step": str(int(step))}
    save_tensors(out / MODEL_FILE, state, meta)
    doc: dict[str, Any] = {"format": CHECKPOINT_FORMAT, "policy": config.to_dict(), "step": int(step)}
    if extra:
        reserved = set(doc) & set(extra)
        if reserved:
            raise ValueError(f"extra must not override {sorted(reserved)}")
        doc.update(extra)
    atomic_write_json(out / CONFIG_FILE, doc)
    return out


def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
    """``config.json`` of a checkpoint folder, checked for its format."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{Path(directory)}: no {CONFIG_FILE} (not a policy checkpoint folder)")
    doc: dict[str, Any] = json.loads(path.read_text())
    if doc.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    return doc


def load_policy(directory: str | Path, device: str | torch.device = "cpu") -> DiffusionPolicy:
    """Rebuild the policy saved by :func:`save_checkpoint`, in eval mode on ``device``.

    A pretrained-encoder path recorded in the config is not reread: the saved weights hold the
    fine-tuned encoder.
    """
    root = Path(directory)
    doc = read_checkpoint_config(root)
    path = root / MODEL_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{root}: no {MODEL_FILE}")
    state = load_bytes(path.read_bytes())
    policy_dict = dict(doc["policy"])
    policy_dict["encoder_weights"] = None
    cfg = PolicyConfig.from_dict(policy_dict)
    norm_state = {k[len(_NORM_PREFIX) :]: v for k, v in state.items() if k.startswith(_NORM_PREFIX)}
    if not norm_state:
        raise ValueError(f"{path}: no normalizer statistics ({_NORM_PREFIX}*)")
    model = DiffusionPolicy(cfg, Normalizer.from_state_dict(norm_state))
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()
