"""Diffusion Policy model: encoders, augmentation, U-Net, loss, deterministic DDIM inference, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from umi_ops.policy.checkpoint import CONFIG_FILE, MODEL_FILE, load_policy, save_checkpoint
from umi_ops.policy.model import DiffusionPolicy, PolicyConfig, policy_config
from umi_ops.policy.normalizer import Normalizer
from umi_ops.policy.representation import layout
from umi_ops.policy.unet import ConditionalUnet1D
from umi_ops.policy.vision import (
    ClipVisionConfig,
    ClipVisionEncoder,
    ImageAugment,
    ResNet18GN,
    load_clip_vision_weights,
)

TINY = {
    "image_size": 32,
    "encoder_width": 16,
    "lowdim_embed_dim": 8,
    "unet_channels": (16, 32),
    "step_embed_dim": 16,
    "action_horizon": 8,
    "n_action_steps": 4,
}


def make_normalizer(n_robots: int, seed: int = 0) -> Normalizer:
    lay = layout(n_robots)
    rng = np.random.default_rng(seed)
    mins, maxs, ident = {}, {}, {}
    for key, lk in (("lowdim", "obs"), ("action", "action")):
        kinds = lay.kinds(lk)  # type: ignore[arg-type]
        lo = rng.uniform(-1.0, 0.0, len(kinds))
        mins[key], maxs[key] = lo, lo + rng.uniform(0.05, 0.5, len(kinds))
        ident[key] = np.array([k == "rot6d" for k in kinds])
    return Normalizer.from_range(mins, maxs, ident)


def make_policy(n_robots: int = 1, seed: int = 0, **overrides: object) -> DiffusionPolicy:
    lay = layout(n_robots)
    cfg = policy_config(
        "small", action_dim=lay.action_dim, lowdim_dim=lay.obs_dim, n_cameras=n_robots, n_robots=n_robots,
        **{**TINY, **overrides},
    )
    torch.manual_seed(seed)
    return DiffusionPolicy(cfg, make_normalizer(n_robots))


def make_batch(policy: DiffusionPolicy, b: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    s = c.image_size
    return {
        "images": torch.randint(0, 256, (b, c.n_cameras, c.obs_horizon, 3, s, s), generator=g, dtype=torch.uint8),
        "lowdim": torch.randn(b, c.obs_horizon, c.lowdim_dim, generator=g) * 0.1,
        "action": torch.randn(b, c.action_horizon, c.action_dim, generator=g) * 0.1,
    }


@pytest.mark.parametrize("n_robots", [1, 2])
def test_loss_and_gradients_reach_every_part(n_robots: int) -> None:
    policy = make_policy(n_robots).train()
    batch = make_batch(policy)
    loss = policy.compute_loss(batch, torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    for name in ("encoders.0.stem.0.weight", f"encoders.{n_robots - 1}.layers.3.1.conv2.weight",
                 "lowdim_encoder.0.weight", "unet.final.1.weight"):
        grad = dict(policy.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    # the same generator seed -> the same loss (augmentation, timesteps and noise all from it)
    again = policy.compute_loss(batch, torch.Generator().manual_seed(0))
    assert torch.equal(loss.detach(), again.detach())


def test_predict_action_shape_and_determinism() -> None:
    policy = make_policy(2).eval()
    obs = {k: v for k, v in make_batch(policy, b=2).items() if k != "action"}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    b = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    c = policy.predict_action(obs, generator=torch.Generator().manual_seed(8))
    assert a.shape == (2, policy.config.action_horizon, policy.config.action_dim) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # un-normalized: clip_sample keeps normalized actions in [-1, 1], i.e. inside the fitted range
    norm = policy.normalizer
    lo, hi = norm.action_min, norm.action_max
    pos_dims = torch.tensor([k != "rot6d" for k in layout(2).kinds("action")])
    assert torch.all(a[..., pos_dims] >= lo[pos_dims] - 1e-5) and torch.all(a[..., pos_dims] <= hi[pos_dims] + 1e-5)


def test_bad_shapes_are_named() -> None:
    policy = make_policy(1)
    batch = make_batch(policy)
    with pytest.raises(ValueError, match=r"images must be \(B, 1, 2, 3, H, W\)"):
        policy.compute_loss({**batch, "images": batch["images"][:, :, :1]})
    with pytest.raises(ValueError, match="action must be"):
        policy.compute_loss({**batch, "action": batch["action"][:, :4]})
    with pytest.raises(ValueError, match="normalizer is fitted for lowdim 50"):
        DiffusionPolicy(policy.config, make_normalizer(2))


def test_config_validation_messages() -> None:
    with pytest.raises(ValueError, match="n_action_steps \\(20\\) must be <= action_horizon \\(16\\)"):
        PolicyConfig(action_dim=10, lowdim_dim=16, n_action_steps=20)
    with pytest.raises(ValueError, match="divisible by 2 \\*\\* \\(levels - 1\\) = 4"):
        PolicyConfig(action_dim=10, lowdim_dim=16, action_horizon=10)
    with pytest.raises(ValueError, match="encoder must be one of"):
        PolicyConfig(action_dim=10, lowdim_dim=16, encoder="resnet50")
    with pytest.raises(ValueError, match="preset must be one of"):
        policy_config("huge", 10, 16)
    cfg = policy_config("paper", 10, 16)
    assert cfg.unet_channels == (256, 512, 1024) and cfg.encoder_width == 64
    assert (cfg.obs_horizon, cfg.action_horizon, cfg.n_action_steps) == (2, 16, 8)
    assert (cfg.num_train_timesteps, cfg.num_inference_steps, cfg.beta_schedule) == (50, 16, "squaredcos_cap_v2")
    assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_augment_train_random_eval_centre_crop() -> None:
    aug = ImageAugment()
    x = torch.rand(4, 3, 32, 32)
    aug.train()
    a1 = aug(x, torch.Generator().manual_seed(0))
    a2 = aug(x, torch.Generator().manual_seed(0))
    a3 = aug(x, torch.Generator().manual_seed(1))
    assert a1.shape == x.shape and torch.equal(a1, a2) and not torch.equal(a1, a3)
    assert a1.min() >= 0 and a1.max() <= 1
    aug.eval()
    e1, e2 = aug(x, torch.Generator().manual_seed(0)), aug(x, torch.Generator().manual_seed(1))
    assert torch.equal(e1, e2)
    # the eval centre crop is the 0.95 window of a constant-gradient image: its values stay in the window
    ramp = torch.linspace(0, 1, 32).view(1, 1, 1, 32).expand(1, 3, 32, 32).contiguous()
    crop = aug(ramp)
    assert crop[..., 0].mean() > ramp[..., 0].mean() and crop[..., -1].mean() < ramp[..., -1].mean()
    # no crop, rotation or jitter: identity even in train mode
    ident = ImageAugment(1.0, 0.0, (0.0, 0.0, 0.0, 0.0)).train()
    assert torch.allclose(ident(x), x, atol=1e-5)


def test_hue_jitter_round_trip_keeps_grey_and_range() -> None:
    aug = ImageAugment(1.0, 0.0, (0.0, 0.0, 0.0, 0.5)).train()
    grey = torch.full((2, 3, 8, 8), 0.4)
    assert torch.allclose(aug(grey, torch.Generator().manual_seed(0)), grey, atol=1e-6)
    x = torch.rand(2, 3, 8, 8)
    y = aug(x, torch.Generator().manual_seed(0))
    # a hue rotation keeps each pixel's max and min channel values (value and chroma)
    assert torch.allclose(y.max(1).values, x.max(1).values, atol=1e-5)
    assert torch.allclose(y.min(1).values, x.min(1).values, atol=1e-5)


def test_resnet18_paper_size_and_pooling() -> None:
    r = ResNet18GN(64)
    assert r.out_dim == 512
    n = sum(p.numel() for p in r.parameters())
    assert 11.1e6 < n < 11.3e6  # torchvision resnet18 without fc: 11.18 M
    s = ResNet18GN(16, pool="spatial_softmax", num_kp=8)
    assert s(torch.rand(2, 3, 32, 32)).shape == (2, 16)
    with pytest.raises(ValueError, match="multiple of 16"):
        ResNet18GN(24)


@pytest.mark.parametrize("channels", [(16,), (16, 32), (16, 32, 64)])
def test_unet_shapes(channels: tuple[int, ...]) -> None:
    net = ConditionalUnet1D(7, 12, channels, step_embed_dim=8)
    out = net(torch.randn(2, 16, 7), torch.tensor([0, 49]), torch.randn(2, 12))
    assert out.shape == (2, 16, 7)
    with pytest.raises(ValueError, match="divisible"):
        ConditionalUnet1D(7, 12, (12, 20))


def test_unet_is_conditioned() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(4, 6, (16, 32), step_embed_dim=8)
    x = torch.randn(1, 8, 4)
    cond = torch.randn(1, 6)
    base = net(x, torch.tensor([3]), cond)
    assert not torch.allclose(base, net(x, torch.tensor([30]), cond))
    assert not torch.allclose(base, net(x, torch.tensor([3]), cond + 1))


def test_clip_loader_hf_names_and_errors(tmp_path: Path) -> None:
    cfg = ClipVisionConfig(image_size=32, patch_size=16, width=32, layers=2, heads=4)
    src = ClipVisionEncoder(cfg)
    for p in src.parameters():
        torch.nn.init.normal_(p, std=0.1)
    hf = {f"vision_model.{k}": v for k, v in src.state_dict().items()}
    hf["vision_model.embeddings.position_ids"] = torch.arange(5).view(1, 5)
    hf["text_model.embeddings.token_embedding.weight"] = torch.zeros(3, 4)
    hf["visual_projection.weight"] = torch.zeros(8, 32)
    path = tmp_path / "clip.safetensors"
    save_file(hf, str(path))
    dst = ClipVisionEncoder(cfg)
    load_clip_vision_weights(dst, path)
    x = torch.rand(2, 3, 32, 32)
    assert torch.equal(src(x), dst(x))
    assert dst(torch.rand(1, 3, 48, 48)).shape == (1, 32)  # other sizes: resampled position embedding
    with pytest.raises(FileNotFoundError, match="pretrained encoder weights not found: .*missing.safetensors"):
        load_clip_vision_weights(dst, tmp_path / "missing.safetensors")
    wrong = ClipVisionEncoder(ClipVisionConfig(image_size=32, patch_size=16, width=64, layers=2, heads=4))
    with pytest.raises(ValueError, match="does not match the encoder"):
        load_clip_vision_weights(wrong, path)


def test_pretrained_encoder_hook_and_lower_lr(tmp_path: Path) -> None:
    torch.manual_seed(3)
    pre = ResNet18GN(16)
    path = tmp_path / "resnet.safetensors"
    save_file(pre.state_dict(), str(path))
    policy = make_policy(2, encoder_weights=str(path))
    for enc in policy.encoders:
        assert torch.equal(enc.state_dict()["stem.0.weight"], pre.state_dict()["stem.0.weight"])
    groups = {g["name"]: g for g in policy.param_groups(3e-4, 1e-6)}
    assert groups["encoder"]["lr"] == pytest.approx(3e-5) and groups["policy"]["lr"] == pytest.approx(3e-4)
    n_all = sum(p.numel() for p in policy.parameters())
    assert sum(p.numel() for g in groups.values() for p in g["params"]) == n_all
    scratch = {g["name"]: g["lr"] for g in make_policy(1).param_groups(3e-4, 1e-6)}
    assert scratch["encoder"] == scratch["policy"] == pytest.approx(3e-4)
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        make_policy(1, encoder_weights=str(tmp_path / "nope.safetensors"))


@pytest.mark.parametrize("n_robots", [1, 2])
def test_save_load_bit_identical(tmp_path: Path, n_robots: int) -> None:
    policy = make_policy(n_robots)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    batch = make_batch(policy)
    for i in range(2):  # move the weights off their initialization
        opt.zero_grad()
        policy.compute_loss(batch, torch.Generator().manual_seed(i)).backward()
        opt.step()
    policy.eval()
    obs = {k: v for k, v in batch.items() if k != "action"}
    expected = policy.predict_action(obs, generator=torch.Generator().manual_seed(11))
    out = save_checkpoint(tmp_path / "ckpt", policy, step=2, extra={"note": "test"})
    assert sorted(p.name for p in out.iterdir()) == [CONFIG_FILE, MODEL_FILE]
    tensors = load_file(str(out / MODEL_FILE))
    assert "normalizer.action_scale" in tensors and "unet.final.1.weight" in tensors
    doc = json.loads((out / CONFIG_FILE).read_text())
    assert doc["step"] == 2 and doc["note"] == "test" and doc["policy"]["n_robots"] == n_robots
    loaded = load_policy(out)
    assert not loaded.training
    got = loaded.predict_action(obs, generator=torch.Generator().manual_seed(11))
    assert torch.equal(expected, got)
    assert torch.equal(loaded.normalizer.lowdim_scale, policy.normalizer.lowdim_scale)


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint folder"):
        load_policy(tmp_path)
    (tmp_path / CONFIG_FILE).write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format 'other'"):
        load_policy(tmp_path)


def test_noise_samples_share_one_observation_encoding() -> None:
    policy = make_policy(1, noise_samples=3).train()
    batch = make_batch(policy, b=2)
    calls: list[int] = []
    enc = policy.encode_obs

    def counting(*args: object, **kwargs: object) -> torch.Tensor:
        out = enc(*args, **kwargs)  # type: ignore[arg-type]
        calls.append(out.shape[0])
        return out

    policy.encode_obs = counting  # type: ignore[method-assign]
    shapes: list[tuple[int, ...]] = []
    hook = policy.unet.register_forward_hook(lambda m, args, out: shapes.append(tuple(out.shape)))
    loss = policy.compute_loss(batch, torch.Generator().manual_seed(0))
    hook.remove()
    assert calls == [2]  # the observation is encoded once per sample
    assert shapes[0][0] == 6  # and denoised three times, each with its own timestep and noise
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="noise_samples must be an int >= 1"):
        make_policy(1, noise_samples=0)


def test_cpu_preset_is_small_and_keeps_where_things_are() -> None:
    lay = layout(1)
    cfg = policy_config("cpu", lay.action_dim, lay.obs_dim, image_size=96)
    assert cfg.encoder_pool == "spatial_softmax" and cfg.encoder_width == 16
    policy = DiffusionPolicy(cfg, make_normalizer(1))
    n = sum(p.numel() for p in policy.parameters())
    assert 1e6 < n < 4e6, n
    batch = make_batch(policy, b=2)
    assert torch.isfinite(policy.compute_loss(batch, torch.Generator().manual_seed(0)))
