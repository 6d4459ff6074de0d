"""Train a Diffusion Policy on an exported training dataset: resumable, single- or multi-process (DDP).

:func:`train` reads the dataset folder (:class:`~umi_ops.policy.data.PolicyDataset`), holds out
whole episodes for validation (:func:`~umi_ops.policy.data.split_episodes`), fits the normalizer on
the training episodes, and runs AdamW (paper: lr 3e-4, betas 0.95/0.999, weight decay 1e-6) with a
cosine schedule after a linear warm-up and an EMA of the weights (Diffusion Policy's power-0.75
schedule, decay up to 0.9999). Output folder ``out_dir``::

    model.safetensors, config.json   the policy checkpoint (EMA weights, normalizer inside),
                                     :mod:`umi_ops.policy.checkpoint`; what to deploy
    train_state.safetensors          everything to resume: raw and EMA weights, optimizer moments,
                                     the schedule, step, RNG states, loss and validation history

Both are rewritten every ``checkpoint_every`` steps and at the end, each file atomically. Run again
with the same ``out_dir`` after a kill and training resumes from the step in ``train_state``; with
``seed`` fixed and ``num_workers`` any, the resumed run draws exactly the batches and noise the
uninterrupted run would have (the sampler order is a function of ``seed`` and the epoch, the
per-step noise generator a function of ``seed``, rank and step).

Validation (every ``val_every`` steps, on the EMA model in eval mode, fixed noise): the diffusion
loss, and the error of DDIM-predicted actions against the demonstrated ones, in the relative TCP
frame whatever the action representation: ``pos_mm``, ``rot_deg``, ``width_mm`` over the whole
horizon and ``*_exec`` over the ``n_action_steps`` executed; ``*_spread`` is the same error of the
training samples' mean action sequence, the spread of the demonstrations a policy must beat.

With ``torchrun`` (``WORLD_SIZE > 1``) every process trains on its shard (``DistributedSampler``)
of a ``DistributedDataParallel`` model (gloo on CPU, nccl on CUDA); only rank 0 validates and
writes. Mixed precision (bf16 autocast) is used on CUDA only.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar, cast

import numpy as np
import torch
import torch.distributed as dist
from diffusers.optimization import get_scheduler
from safetensors.torch import load as load_bytes
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from umi_ops.policy.checkpoint import CONFIG_FILE, MODEL_FILE, save_checkpoint, save_tensors
from umi_ops.policy.config import TrainConfig
from umi_ops.policy.data import PolicyDataConfig, PolicyDataset, dataset_stats_for_normalizer, split_episodes
from umi_ops.policy.evaluate import mean_action_chunk
from umi_ops.policy.model import DiffusionPolicy, PolicyConfig, policy_config
from umi_ops.policy.normalizer import Normalizer
from umi_ops.policy.representation import action_errors, actions_to_poses, check_repr, mat_to_pose9d
from umi_ops.policy.rng import seeded

__all__ = ["EMA", "STATE_FILE", "TrainConfig", "TrainResult", "relative_equivalent", "train"]

STATE_FILE = "train_state.safetensors"
_STATE_FORMAT = "umi_ops.policy.train_state/1"


@dataclass
class TrainResult:
    """What :func:`train` did. ``loss_history``: (step, mean training loss since the previous entry);
    ``val_history``: one dict per validation (``step``, ``val_loss``, ``pos_mm``, ``rot_deg``,
    ``width_mm``, ``*_exec`` over the executed steps, ``*_spread`` of the mean training action)."""

    out_dir: Path
    step: int
    resumed_from: int | None
    loss_history: list[tuple[int, float]]
    val_history: list[dict[str, float]]
    samples_per_s: float
    wall_s: float
    n_train_episodes: int
    n_val_episodes: int
    n_train_samples: int
    n_val_samples: int
    policy: DiffusionPolicy  # EMA weights (raw when ema=False), eval mode
    model: DiffusionPolicy  # raw trained weights
    world_size: int = 1  # processes that trained it (torchrun)
    param_digest: str = ""  # sha256 of the raw weights, the same on every process (checked across them)

    @property
    def final_loss(self) -> float:
        return self.loss_history[-1][1] if self.loss_history else float("nan")

    @property
    def val(self) -> dict[str, float] | None:
        return self.val_history[-1] if self.val_history else None


M = TypeVar("M", bound=nn.Module)


class EMA(Generic[M]):
    """Exponential moving average of a model's weights (Diffusion Policy's ``EMAModel``): the ``n``-th
    update (from 0) has ``decay = 1 - n ** -power`` clamped to [0, max_decay], 0 for the first two."""

    def __init__(self, model: M, power: float = 0.75, max_decay: float = 0.9999) -> None:
        import copy

        self.model: M = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.step = 0

    def decay(self) -> float:
        """Decay of the next update; ``step`` updates done so far (0 and 1: plain copies)."""
        k = self.step - 1
        if k <= 0:
            return 0.0
        return float(min(self.max_decay, max(0.0, 1.0 - (1.0 + k) ** -self.power)))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        self.step += 1
        for ema_p, p in zip(self.model.parameters(), model.parameters(), strict=True):
            if p.requires_grad:
                ema_p.mul_(d).add_(p.detach(), alpha=1.0 - d)
            else:
                ema_p.copy_(p)
        for ema_b, b in zip(self.model.buffers(), model.buffers(), strict=True):
            ema_b.copy_(b)


class _ResumableSampler(DistributedSampler[int]):
    """DistributedSampler that can start ``skip`` samples into its epoch (for resuming mid-epoch)."""

    skip = 0

    def __iter__(self) -> Iterator[int]:
        return iter(list(super().__iter__())[self.skip :])

    def __len__(self) -> int:
        return self.num_samples - self.skip


@dataclass
class _Dist:
    rank: int
    world: int
    local_rank: int
    initialized_here: bool

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_hint: str | None) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(0, 1, 0, False)
    here = False
    if not dist.is_initialized():
        cuda = torch.cuda.is_available() and (device_hint is None or device_hint.startswith("cuda"))
        dist.init_process_group("nccl" if cuda else "gloo")
        here = True
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), here)


def _device(cfg: TrainConfig, d: _Dist) -> torch.device:
    if cfg.device is not None:
        dev = torch.device(cfg.device)
        if dev.type == "cuda" and dev.index is None and d.world > 1:
            dev = torch.device("cuda", d.local_rank)
        return dev
    return torch.device("cuda", d.local_rank) if torch.cuda.is_available() else torch.device("cpu")


def param_digest(model: nn.Module) -> str:
    """sha256 over the model's parameters and buffers (names and bytes, in state-dict order)."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _agreed_digest(model: nn.Module, d: _Dist) -> str:
    """This process's :func:`param_digest`, checked against every other process's (a RuntimeError naming the
    ranks that differ: DistributedDataParallel must keep them in step)."""
    mine = param_digest(model)
    if d.world == 1:
        return mine
    every: list[str | None] = [None] * d.world
    dist.all_gather_object(every, mine)
    odd = [r for r, x in enumerate(every) if x != every[0]]
    if odd:
        raise RuntimeError(f"parameters differ across processes after training: ranks {odd} differ from rank 0")
    return mine


def _step_generator(seed: int, stream: int, step: int, device: torch.device) -> torch.Generator:
    """The generator of one validation batch: a function of (seed, stream 0, batch) only."""
    return seeded(seed, stream, step, device=device)


def _sample_generators(seed: int, step: int, batch: int, d: _Dist, device: torch.device) -> list[torch.Generator]:
    """One generator per sample of this process's batch at ``step``: a function of (seed, the sample's place in
    the global batch, step) only. This process's ``j``-th sample is place ``j * world + rank`` of the global batch
    (the :class:`DistributedSampler` deals the epoch's order out in turn), so ``world`` processes of ``batch``
    samples draw exactly what one process with the global batch draws (stream 0 is validation)."""
    return [seeded(seed, 1 + j * d.world + d.rank, step, device=device) for j in range(batch)]


def relative_equivalent(action: Tensor, action_repr: str, n_robots: int) -> Tensor:
    """Actions (B, Ta, 10 * n_robots) in ``action_repr`` -> the same motion as relative actions up to a
    rigid change of frame (poses integrated from an identity current pose), so position-error norms
    and rotation-error angles are those of the relative TCP trajectory."""
    if check_repr(action_repr) == "relative":
        return action
    out = []
    for a in action.detach().cpu().double().numpy():
        poses, widths = actions_to_poses(a, np.tile(np.eye(4), (n_robots, 1, 1)), check_repr(action_repr))
        out.append(np.concatenate([np.concatenate([mat_to_pose9d(poses[i]), widths[i][:, None]], -1)
                                   for i in range(n_robots)], -1))
    return torch.from_numpy(np.stack(out)).to(action.dtype)


# ---------------------------------------------------------------------------------------------- state I/O


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], list[dict[str, Any]]]:
    sd = opt.state_dict()
    tensors = {f"optim.{i}.{k}": v for i, st in sd["state"].items() for k, v in st.items() if isinstance(v, Tensor)}
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, groups


def _optimizer_state(tensors: dict[str, Tensor], groups: list[dict[str, Any]]) -> dict[str, Any]:
    state: dict[int, dict[str, Tensor]] = {}
    for name, t in tensors.items():
        if name.startswith("optim."):
            _, i, k = name.split(".", 2)
            state.setdefault(int(i), {})[k] = t
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    return {"state": state, "param_groups": groups}


def _rng_tensors() -> tuple[dict[str, Tensor], dict[str, Any]]:
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    np_state = cast(tuple[Any, ...], np.random.get_state(legacy=True))
    tensors["rng.numpy"] = torch.from_numpy(np.asarray(np_state[1], dtype=np.int64))
    meta = {"numpy": [np_state[0], int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "python": json.loads(json.dumps(random.getstate()))}
    return tensors, meta


def _restore_rng(tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available():
        states = [tensors[f"rng.cuda.{i}"] for i in range(torch.cuda.device_count()) if f"rng.cuda.{i}" in tensors]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)
    kind, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((kind, tensors["rng.numpy"].numpy().astype(np.uint32), pos, has_gauss, cached))
    v, internal, gauss = meta["python"]
    random.setstate((v, tuple(internal), gauss))


@dataclass
class _Loaded:
    step: int
    meta: dict[str, Any]
    tensors: dict[str, Tensor]


def _load_state(out_dir: Path) -> _Loaded | None:
    path = out_dir / STATE_FILE
    if not path.is_file():
        return None
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        raw_meta = f.metadata() or {}
    if raw_meta.get("format") != _STATE_FORMAT:
        raise ValueError(f"{path}: format {raw_meta.get('format')!r}, expected {_STATE_FORMAT!r}")
    meta = json.loads(raw_meta["state"])
    return _Loaded(int(meta["step"]), meta, load_bytes(path.read_bytes()))


def _prefixed(tensors: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


# ---------------------------------------------------------------------------------------------- training


def _data_config(cfg: TrainConfig, dataset_dir: Path) -> tuple[PolicyDataConfig, PolicyDataset]:
    probe = PolicyDataset(dataset_dir, PolicyDataConfig(cfg.obs_horizon, cfg.action_horizon, 1, cfg.action_repr))  # type: ignore[arg-type]
    ds = cfg.down_sample_steps
    if ds is None:
        ds = max(1, round(probe.fps / cfg.policy_hz)) if probe.fps else 1
    data_cfg = PolicyDataConfig(cfg.obs_horizon, cfg.action_horizon, ds, cfg.action_repr)  # type: ignore[arg-type]
    return data_cfg, probe


def _mean_action_tensor(ds: PolicyDataset) -> Tensor:
    """The training samples' mean action sequence (Ta, action_dim): the reference for the ``*_spread`` errors."""
    return torch.from_numpy(mean_action_chunk(ds)).float()


@torch.no_grad()
def _validate(policy: DiffusionPolicy, loader: DataLoader[dict[str, Tensor]], cfg: TrainConfig, step: int,
              mean_action: Tensor) -> dict[str, float]:
    policy.eval()
    c = policy.config
    dev = policy.device
    losses: list[float] = []
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(loader):
        if i >= cfg.val_batches:
            break
        gen = _step_generator(cfg.seed, 0, i, dev)  # the same noise at every validation
        losses.append(float(policy.compute_loss(batch, gen)))
        pred = policy.predict_action({"images": batch["images"], "lowdim": batch["lowdim"]}, generator=gen).cpu()
        gt = batch["action"].float()
        p_rel = relative_equivalent(pred, c.action_repr, c.n_robots)
        g_rel = relative_equivalent(gt, c.action_repr, c.n_robots)
        b = len(gt)
        k = c.n_action_steps
        m_rel = relative_equivalent(mean_action.expand_as(gt), c.action_repr, c.n_robots)
        for suffix, sl, src in (("", slice(None), p_rel), ("_exec", slice(0, k), p_rel), ("_spread", slice(None), m_rel)):
            errs = action_errors(src[:, sl], g_rel[:, sl], c.n_robots)
            for name, v in errs.items():
                sums[name + suffix] = sums.get(name + suffix, 0.0) + float(v) * b
        n += b
    out = {"step": float(step), "val_loss": float(np.mean(losses)) if losses else float("nan")}
    out.update({k: v / max(n, 1) for k, v in sums.items()})
    return out


PROGRESS_LINE_S = 30.0  # seconds between progress lines when the output is not a terminal


def _duration(s: float) -> str:
    """``1h02m``, ``3m05s``, ``42s`` (``?`` when unknown)."""
    if not math.isfinite(s):
        return "?"
    n = round(s)
    h, rem = divmod(n, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


def train(
    dataset_dir: str | Path,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    progress: bool = True,
    *,
    on_step: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Train (or resume training) a policy on ``dataset_dir``, writing checkpoints to ``out_dir``.

    ``on_step(step, loss)`` is called after every optimizer step (and after that step's checkpoint);
    an exception it raises stops training there, as a kill would.
    """
    cfg = config or TrainConfig()
    dataset_dir, out = Path(dataset_dir), Path(out_dir)
    d = _init_distributed(cfg.device)
    try:
        return _train(dataset_dir, out, cfg, progress, on_step, d)
    finally:
        if d.initialized_here:
            dist.destroy_process_group()


def _loaders(train_ds: PolicyDataset, val_ds: PolicyDataset | None, cfg: TrainConfig, d: _Dist,
             device: torch.device) -> tuple[_ResumableSampler, DataLoader[Any], DataLoader[Any] | None, int]:
    """The resumable training sampler and loader (this rank's shard), the validation loader (rank 0 only) and the
    batch size per process (``cfg.batch_size``, or fewer when the shard is smaller, with a warning)."""
    sampler = _ResumableSampler(train_ds, num_replicas=d.world, rank=d.rank, shuffle=True, seed=cfg.seed,
                                drop_last=True)
    per_rank = sampler.num_samples
    batch_size = cfg.batch_size
    if per_rank < batch_size:
        warnings.warn(f"batch_size {batch_size} > {per_rank} training samples per process; using {per_rank}",
                      stacklevel=3)
        batch_size = per_rank
    pin = device.type == "cuda"
    loader = DataLoader(train_ds, batch_size=batch_size, sampler=sampler, num_workers=cfg.num_workers,
                        drop_last=True, pin_memory=pin, persistent_workers=False,
                        generator=torch.Generator().manual_seed(cfg.seed))
    val_loader = None
    if val_ds is not None and len(val_ds) > 0 and d.main:
        # the global batch: the figures of N processes are those of one process with N times the batch
        val_loader = DataLoader(val_ds, batch_size=batch_size * d.world, shuffle=False, num_workers=cfg.num_workers,
                                pin_memory=pin)
    return sampler, loader, val_loader, batch_size


def _resume(loaded: Any, model: DiffusionPolicy, ema: EMA[DiffusionPolicy] | None, opt: torch.optim.Optimizer,
            sched: Any) -> tuple[int, list[tuple[int, float]], list[dict[str, float]]]:
    """Put the saved training state (``train_state.safetensors``) back: weights, EMA, optimizer moments, schedule,
    RNG states; returns the step and the loss and validation histories so far."""
    model.load_state_dict(_prefixed(loaded.tensors, "model."))
    if ema is not None:
        ema_state = _prefixed(loaded.tensors, "ema.")
        ema.model.load_state_dict(ema_state if ema_state else model.state_dict())
        ema.step = int(loaded.meta.get("ema_step", loaded.step))
    opt.load_state_dict(_optimizer_state(_prefixed(loaded.tensors, ""), loaded.meta["optimizer_groups"]))
    sched.load_state_dict(loaded.meta["scheduler"])
    _restore_rng(loaded.tensors, loaded.meta["rng"])
    loss_history = [(int(s), float(v)) for s, v in loaded.meta.get("loss_history", [])]
    return int(loaded.step), loss_history, list(loaded.meta.get("val_history", []))


def _save(out: Path, at: int, model: DiffusionPolicy, ema: EMA[DiffusionPolicy] | None, normalizer: Normalizer,
          opt: torch.optim.Optimizer, sched: Any, policy_cfg: PolicyConfig, cfg: TrainConfig, data_doc: dict[str, Any],
          loss_history: list[tuple[int, float]], val_history: list[dict[str, float]]) -> None:
    """Write everything to resume from step ``at`` (``train_state.safetensors``) and the checkpoint to deploy
    (EMA weights; also under ``snapshots/`` every ``snapshot_every`` steps), each file atomically."""
    opt_tensors, groups = _optimizer_tensors(opt)
    rng_tensors, rng_meta = _rng_tensors()
    tensors: dict[str, Tensor] = {f"model.{k}": v for k, v in model.state_dict().items()}
    if ema is not None:
        tensors.update({f"ema.{k}": v for k, v in ema.model.state_dict().items()})
    tensors.update({f"normalizer.{k}": v for k, v in normalizer.state_dict().items()})
    tensors.update(opt_tensors)
    tensors.update(rng_tensors)
    meta = {
        "step": at, "ema_step": ema.step if ema is not None else 0, "policy": policy_cfg.to_dict(),
        "train": cfg.to_dict(), "data": data_doc, "optimizer_groups": groups,
        "scheduler": sched.state_dict(), "rng": rng_meta, "loss_history": loss_history,
        "val_history": val_history,
    }
    save_tensors(out / STATE_FILE, tensors, {"format": _STATE_FORMAT, "state": json.dumps(meta)})
    final = ema.model if ema is not None else model
    extra = {"data": data_doc, "train": cfg.to_dict(), "val": val_history[-1] if val_history else None}
    save_checkpoint(out, final, normalizer, policy_cfg, step=at, extra=extra)
    if cfg.snapshot_every and at % cfg.snapshot_every == 0:
        save_checkpoint(out / "snapshots" / f"step_{at:06d}", final, normalizer, policy_cfg, step=at, extra=extra)


def _train(dataset_dir: Path, out: Path, cfg: TrainConfig, progress: bool,
           on_step: Callable[[int, float], None] | None, d: _Dist) -> TrainResult:
    t_start = time.perf_counter()
    device = _device(cfg, d)
    data_cfg, probe = _data_config(cfg, dataset_dir)
    train_eps, val_eps = split_episodes(probe.n_episodes, cfg.val_fraction, cfg.seed)
    if cfg.train_episodes_limit is not None:
        train_eps = train_eps[:cfg.train_episodes_limit]
    cache = int(cfg.image_cache_gib * 2**30)
    train_ds = PolicyDataset(dataset_dir, data_cfg, train_eps, cache_bytes=cache)
    val_ds = PolicyDataset(dataset_dir, data_cfg, val_eps, cache_bytes=cache) if val_eps else None
    if len(train_ds) == 0:
        raise ValueError(f"{dataset_dir}: no training samples in episodes {train_eps}")
    h, w = train_ds.image_hw
    policy_cfg = policy_config(
        cfg.preset, train_ds.action_dim, train_ds.obs_dim, n_cameras=len(train_ds.camera_keys),
        n_robots=train_ds.n_robots, action_repr=cfg.action_repr, obs_horizon=cfg.obs_horizon,
        action_horizon=cfg.action_horizon, n_action_steps=cfg.n_action_steps, image_size=h,
        **cfg.policy_overrides,
    )

    loaded = _load_state(out)
    if loaded is not None:
        saved_policy = PolicyConfig.from_dict(loaded.meta["policy"])
        if saved_policy.to_dict() != policy_cfg.to_dict():
            raise ValueError(
                f"{out / STATE_FILE} was trained with another policy config; use a new out_dir or the same "
                f"settings (saved {saved_policy.to_dict()}, now {policy_cfg.to_dict()})"
            )
        normalizer = Normalizer.from_state_dict(_prefixed(loaded.tensors, "normalizer."))
    else:
        normalizer = dataset_stats_for_normalizer(train_ds)

    torch.manual_seed(cfg.seed)
    model = DiffusionPolicy(policy_cfg, normalizer).to(device)
    ema: EMA[DiffusionPolicy] | None = EMA(model, cfg.ema_power, cfg.ema_max_decay) if cfg.ema else None
    opt = torch.optim.AdamW(model.param_groups(cfg.lr, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps,
                            weight_decay=cfg.weight_decay)
    sched = get_scheduler(cfg.lr_schedule, opt, num_warmup_steps=min(cfg.warmup_steps, cfg.max_steps),
                          num_training_steps=cfg.max_steps)
    step, loss_history, val_history = _resume(loaded, model, ema, opt, sched) if loaded is not None else (0, [], [])
    resumed_from = step if loaded is not None else None

    ddp: nn.Module = model
    if d.world > 1:
        ddp = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    sampler, loader, val_loader, batch_size = _loaders(train_ds, val_ds, cfg, d, device)
    steps_per_epoch = sampler.num_samples // batch_size
    amp = cfg.mixed_precision and device.type == "cuda"

    data_doc = {
        "obs_horizon": data_cfg.obs_horizon, "action_horizon": data_cfg.action_horizon,
        "down_sample_steps": data_cfg.down_sample_steps, "action_repr": data_cfg.action_repr,
        "camera_keys": list(train_ds.camera_keys), "include_wrt_start": data_cfg.include_wrt_start,
        "action_padding": data_cfg.action_padding, "image_hw": [h, w], "fps": train_ds.fps,
        "dataset": str(dataset_dir), "train_episodes": train_eps, "val_episodes": val_eps,
    }

    def save(at: int) -> None:
        if d.main:
            _save(out, at, model, ema, normalizer, opt, sched, policy_cfg, cfg, data_doc, loss_history, val_history)

    mean_action: Tensor | None = None

    def validate(at: int) -> None:
        nonlocal mean_action
        if val_loader is not None:
            target = ema.model if ema is not None else model
            was_training = target.training
            if mean_action is None:
                mean_action = _mean_action_tensor(train_ds)
            val_history.append(_validate(target, val_loader, cfg, at, mean_action))
            target.train(was_training)
        if d.world > 1:
            dist.barrier()

    out.mkdir(parents=True, exist_ok=True)
    # A bar on a terminal; to a log file (not a terminal) a line every PROGRESS_LINE_S instead of bar redraws.
    show = progress and d.main
    interactive = show and sys.stderr.isatty()
    bar = tqdm(total=cfg.max_steps, initial=step, disable=not interactive, desc="train", unit="step",
               dynamic_ncols=True)
    say = bar.write if interactive else (lambda text: print(text, flush=True))
    model.train()
    window: list[float] = []
    n_samples, t_loop = 0, time.perf_counter()
    first_step, t_line = step, t_loop
    if show and not interactive:
        say(f"train: step {step}/{cfg.max_steps}, {len(train_ds)} training samples, batch {batch_size * d.world}")
    try:
        while step < cfg.max_steps:
            epoch, within = divmod(step, steps_per_epoch)
            sampler.set_epoch(epoch)
            sampler.skip = within * batch_size
            for batch in loader:
                gen = _sample_generators(cfg.seed, step, batch_size, d, device)
                batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
                with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
                    loss = ddp(batch, generator=gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(model)
                step += 1
                n_samples += batch_size * d.world
                lv = float(loss.detach())
                if not math.isfinite(lv):
                    raise FloatingPointError(f"training loss is {lv} at step {step}")
                window.append(lv)
                if step % cfg.log_every == 0 or step == cfg.max_steps:
                    loss_history.append((step, float(np.mean(window))))
                    window = []
                bar.update(1)
                bar.set_postfix(loss=f"{lv:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}")
                now = time.perf_counter()
                if show and not interactive and (now - t_line >= PROGRESS_LINE_S or step == cfg.max_steps):
                    t_line = now
                    rate = (step - first_step) / max(now - t_loop, 1e-9)
                    eta = (cfg.max_steps - step) / rate if rate > 0 else math.inf
                    say(f"train: step {step}/{cfg.max_steps} ({100 * step / cfg.max_steps:.0f} %), loss {lv:.4f}, "
                        f"{rate * batch_size * d.world:.1f} samples/s, ETA {_duration(eta)}")
                if step % cfg.val_every == 0 or step == cfg.max_steps:
                    validate(step)
                    if d.main and val_history and progress:
                        v = val_history[-1]
                        say(f"step {step}: val loss {v['val_loss']:.4f}, action error {v['pos_mm']:.1f} mm, "
                                  f"{v['rot_deg']:.2f} deg, width {v['width_mm']:.1f} mm (mean-action reference "
                                  f"{v['pos_mm_spread']:.1f} mm, {v['rot_deg_spread']:.2f} deg)")
                if (step % cfg.checkpoint_every == 0 or step == cfg.max_steps
                        or (cfg.snapshot_every and step % cfg.snapshot_every == 0)):
                    save(step)
                if on_step is not None:
                    on_step(step, lv)
                if step >= cfg.max_steps:
                    break
    finally:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    digest = _agreed_digest(model, d)
    final = ema.model if ema is not None else model
    if not (out / MODEL_FILE).is_file() or not (out / CONFIG_FILE).is_file():
        save(step)  # resumed at max_steps: nothing ran, make sure the checkpoint is there
    return TrainResult(
        out_dir=out, step=step, resumed_from=resumed_from, loss_history=loss_history, val_history=val_history,
        samples_per_s=n_samples / loop_s if loop_s > 0 and n_samples else 0.0,
        wall_s=time.perf_counter() - t_start, n_train_episodes=len(train_eps), n_val_episodes=len(val_eps),
        n_train_samples=len(train_ds), n_val_samples=len(val_ds) if val_ds is not None else 0,
        policy=final.eval(), model=model, world_size=d.world, param_digest=digest,
    )

