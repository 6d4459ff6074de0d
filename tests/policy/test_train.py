"""Training: a few steps per action representation and gripper count, overfitting, resume, validation errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from tests.fixtures.synthetic import smooth_lowdim
from umi_ops.datasets.zarr_export import ReplayBufferWriter
from umi_ops.policy.checkpoint import CONFIG_FILE, MODEL_FILE, load_policy
from umi_ops.policy.representation import action_errors, actions_from_poses, pose_to_mat
from umi_ops.policy.train import EMA, STATE_FILE, TrainConfig, relative_equivalent, train

HW = (32, 32)
TINY = {"encoder_width": 16, "lowdim_embed_dim": 8, "unet_channels": (16, 32), "step_embed_dim": 16}


def write_dataset(root: Path, n_robots: int, lengths: tuple[int, ...] = (12, 10, 11), seed: int = 0) -> Path:
    """A replay buffer of smooth random TCP trajectories; each frame's brightness follows the step."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    w = ReplayBufferWriter(root / "replay_buffer.zarr", n_robots, HW, image_codec="blosc",
                           attrs={"umi_ops": {"fps": 20, "n_robots": n_robots}})
    for n in lengths:
        low = smooth_lowdim(rng, n, n_robots, width=np.linspace(0.02, 0.08, n))
        w.begin_episode(n, low)
        for c in range(n_robots):
            frames = rng.integers(0, 40, size=(n, *HW, 3), dtype=np.uint8)
            frames += (np.linspace(0, 200, n).astype(np.uint8))[:, None, None, None]
            w.write_images(c, 0, frames)
        w.end_episode()
    return root


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("single"), 1)


@pytest.fixture(scope="module")
def bimanual(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("bimanual"), 2, seed=1)


def tiny_config(**kw: object) -> TrainConfig:
    base: dict[str, object] = {
        "max_steps": 3, "batch_size": 4, "warmup_steps": 1, "val_every": 3, "checkpoint_every": 3, "log_every": 1,
        "val_fraction": 0.34, "val_batches": 1, "action_horizon": 8, "n_action_steps": 4, "policy_overrides": TINY,
    }
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(("n_robots", "action_repr"), [(1, "relative"), (1, "delta"), (1, "absolute"),
                                                       (2, "relative"), (2, "delta")])
def test_few_steps_write_a_loadable_checkpoint(single: Path, bimanual: Path, tmp_path: Path, n_robots: int,
                                               action_repr: str) -> None:
    data = single if n_robots == 1 else bimanual
    res = train(data, tmp_path / "run", tiny_config(action_repr=action_repr), progress=False)
    assert res.step == 3 and res.resumed_from is None
    assert (res.n_train_episodes, res.n_val_episodes) == (2, 1)
    assert [s for s, _ in res.loss_history] == [1, 2, 3] and all(np.isfinite(v) for _, v in res.loss_history)
    val = res.val
    assert val is not None and val["step"] == 3
    for key in ("val_loss", "pos_mm", "rot_deg", "width_mm", "pos_mm_exec", "rot_deg_exec", "width_mm_exec",
                "pos_mm_spread", "rot_deg_spread", "width_mm_spread"):
        assert np.isfinite(val[key]) and val[key] >= 0, key
    names = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert names == [CONFIG_FILE, MODEL_FILE, STATE_FILE]
    doc = json.loads((tmp_path / "run" / CONFIG_FILE).read_text())
    assert doc["step"] == 3 and doc["data"]["action_repr"] == action_repr and doc["policy"]["n_cameras"] == n_robots
    assert doc["val"]["pos_mm"] == pytest.approx(val["pos_mm"])
    policy = load_policy(tmp_path / "run")
    assert policy.config.action_dim == 10 * n_robots and policy.config.action_repr == action_repr
    obs = {"images": torch.zeros(1, n_robots, 2, 3, *HW, dtype=torch.uint8),
           "lowdim": torch.zeros(1, 2, policy.config.lowdim_dim)}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert a.shape == (1, 8, 10 * n_robots)
    # the checkpoint holds the EMA weights, the train state the raw ones too
    state = load_file(str(tmp_path / "run" / STATE_FILE))
    assert any(k.startswith("ema.") for k in state) and any(k.startswith("optim.") for k in state)
    assert torch.equal(load_file(str(tmp_path / "run" / MODEL_FILE))["unet.final.1.weight"],
                       state["ema.unet.final.1.weight"])


@pytest.mark.slow
def test_overfits_a_tiny_dataset(tmp_path: Path) -> None:
    """Six samples, no augmentation: the diffusion loss (mean of 10 steps) falls at least 10x. A one-level
    U-Net: Diffusion Policy's multi-level net routes the output through the coarsest level (its first
    skip is unused), which memorizes far more slowly at this width."""
    data = write_dataset(tmp_path / "data", 1, lengths=(6,), seed=3)
    cfg = tiny_config(max_steps=500, batch_size=6, lr=3e-3, warmup_steps=10, val_fraction=0.0, val_every=1000,
                      checkpoint_every=1000, log_every=10, ema=False,
                      policy_overrides={**TINY, "unet_channels": (64,), "crop_ratio": 1.0, "rotation_deg": 0.0,
                                        "color_jitter": (0.0, 0.0, 0.0, 0.0)})
    res = train(data, tmp_path / "run", cfg, progress=False)
    first, last = res.loss_history[0][1], min(v for _, v in res.loss_history[-5:])
    assert last * 10 <= first, res.loss_history
    # DDIM sampling works: the trained model's sampled actions are far closer to the training actions
    # than those of the same network untrained (an inference bug would leave them as far).
    from umi_ops.policy.data import PolicyDataConfig, PolicyDataset
    from umi_ops.policy.model import DiffusionPolicy

    ds = PolicyDataset(data, PolicyDataConfig(action_horizon=res.model.config.action_horizon))
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    obs = {"images": batch["images"], "lowdim": batch["lowdim"]}
    torch.manual_seed(0)
    fresh = DiffusionPolicy(res.model.config, res.model.normalizer).eval()
    errs = [action_errors(m.predict_action(obs, generator=torch.Generator().manual_seed(0)).double(),
                          batch["action"].double(), 1) for m in (res.model.eval(), fresh)]
    assert float(errs[0]["rot_deg"]) < 0.5 * float(errs[1]["rot_deg"]), errs
    assert float(errs[0]["pos_mm"]) < float(errs[1]["pos_mm"]), errs


def test_resume_after_interruption_matches_uninterrupted(single: Path, tmp_path: Path) -> None:
    cfg = tiny_config(max_steps=6, checkpoint_every=3, val_every=3)
    ref = train(single, tmp_path / "ref", cfg, progress=False)

    class Killed(Exception):
        pass

    def kill_at_4(step: int, loss: float) -> None:
        if step == 4:
            raise Killed

    with pytest.raises(Killed):
        train(single, tmp_path / "run", cfg, progress=False, on_step=kill_at_4)
    assert json.loads((tmp_path / "run" / CONFIG_FILE).read_text())["step"] == 3
    res = train(single, tmp_path / "run", cfg, progress=False)
    assert res.resumed_from == 3 and res.step == 6
    assert [s for s, _ in res.loss_history] == [1, 2, 3, 4, 5, 6]
    assert res.loss_history == ref.loss_history  # the same batches and noise as without the kill
    for (k, a), b in zip(ref.model.state_dict().items(), res.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    for (k, a), b in zip(ref.policy.state_dict().items(), res.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    assert [v["step"] for v in res.val_history] == [3, 6]
    # a finished run resumed does nothing more
    again = train(single, tmp_path / "run", cfg, progress=False)
    assert again.resumed_from == 6 and again.step == 6


def test_resume_refuses_another_architecture(single: Path, tmp_path: Path) -> None:
    train(single, tmp_path / "run", tiny_config(max_steps=1, checkpoint_every=1), progress=False)
    other = tiny_config(max_steps=2, policy_overrides={**TINY, "unet_channels": (16, 32, 64)})
    with pytest.raises(ValueError, match="another policy config"):
        train(single, tmp_path / "run", other, progress=False)


def test_relative_equivalent_errors_do_not_depend_on_the_representation() -> None:
    rng = np.random.default_rng(0)
    n_robots, ta = 2, 8
    T_cur = pose_to_mat(rng.normal(size=(n_robots, 3)), rng.normal(size=(n_robots, 3)))

    def future(noise: float) -> np.ndarray:
        return pose_to_mat(rng.normal(scale=noise, size=(n_robots, ta, 3)) + T_cur[:, None, :3, 3],
                           rng.normal(scale=noise, size=(n_robots, ta, 3)))

    gt, pred = future(0.05), future(0.05)
    wg, wp = rng.uniform(0, 0.08, (n_robots, ta)), rng.uniform(0, 0.08, (n_robots, ta))
    errs = {}
    for rep in ("relative", "delta", "absolute"):
        a_gt = torch.from_numpy(actions_from_poses(gt, wg, T_cur, rep))[None]  # type: ignore[arg-type]
        a_pr = torch.from_numpy(actions_from_poses(pred, wp, T_cur, rep))[None]  # type: ignore[arg-type]
        errs[rep] = action_errors(relative_equivalent(a_pr, rep, n_robots), relative_equivalent(a_gt, rep, n_robots),
                                  n_robots)
    for rep in ("delta", "absolute"):
        for k in ("pos_mm", "rot_deg", "width_mm"):
            assert float(errs[rep][k]) == pytest.approx(float(errs["relative"][k]), rel=1e-9, abs=1e-9), (rep, k)
    assert float(errs["relative"]["pos_mm"]) > 1.0


def test_ema_decay_schedule() -> None:
    model = torch.nn.Linear(2, 2)
    ema = EMA(model, power=0.75, max_decay=0.9999)
    decays = []
    for _ in range(4):
        decays.append(ema.decay())
        ema.update(model)
    assert decays[:2] == [0.0, 0.0]
    assert decays[2] == pytest.approx(1 - 2 ** -0.75) and decays[3] == pytest.approx(1 - 3 ** -0.75)
    with torch.no_grad():
        model.weight.add_(1.0)
    before = ema.model.weight.clone()
    d = ema.decay()
    ema.update(model)
    assert torch.allclose(ema.model.weight, d * before + (1 - d) * model.weight)
    ema.step = 10**9
    assert ema.decay() == 0.9999


def test_config_messages() -> None:
    with pytest.raises(ValueError, match="preset must be one of"):
        TrainConfig(preset="tiny")
    with pytest.raises(ValueError, match="action representation must be one of"):
        TrainConfig(action_repr="velocity")
    with pytest.raises(ValueError, match="policy_overrides has field\\(s\\) \\['action_dim'\\]"):
        TrainConfig(policy_overrides={"action_dim": 3})
    with pytest.raises(ValueError, match="max_steps must be an int >= 1, got 0"):
        TrainConfig(max_steps=0)


def test_umi_train_command(single: Path, tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from umi_ops.policy.cli import train_command

    app = typer.Typer()
    app.command("train")(train_command)
    app.command("noop")(lambda: None)  # a group, so that "train" is a subcommand as under umi
    args = ["train", "--dataset", str(single), "--out", str(tmp_path / "run"), "--max-steps", "2",
            "--batch-size", "4", "--action-repr", "delta", "--action-horizon", "8", "--n-action-steps", "4",
            "--val-every", "2", "--warmup-steps", "1", "--no-progress"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "trained 2 steps" in res.output and "validation (1 held-out episodes)" in res.output
    doc = json.loads((tmp_path / "run" / CONFIG_FILE).read_text())
    assert doc["policy"]["unet_channels"] == [64, 128, 256] and doc["data"]["action_repr"] == "delta"
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 5_000
    bad = CliRunner().invoke(app, [*args[:5], "--preset", "huge"])
    assert bad.exit_code == 2 and "preset must be one of" in bad.output


def test_snapshots_and_train_episode_limit(single: Path, tmp_path: Path) -> None:
    cfg = tiny_config(max_steps=4, snapshot_every=2, checkpoint_every=4, val_every=4, val_fraction=0.0,
                      train_episodes_limit=2)
    res = train(single, tmp_path / "run", cfg, progress=False)
    assert res.n_train_episodes == 2 and res.n_val_episodes == 0  # the first two of the three episodes
    snaps = sorted(p.name for p in (tmp_path / "run" / "snapshots").iterdir())
    assert snaps == ["step_000002", "step_000004"]
    for name, step in (("step_000002", 2), ("step_000004", 4)):
        doc = json.loads((tmp_path / "run" / "snapshots" / name / CONFIG_FILE).read_text())
        assert doc["step"] == step and doc["data"]["train_episodes"] == [0, 1]
        load_policy(tmp_path / "run" / "snapshots" / name)  # each a loadable checkpoint
    final = load_file(str(tmp_path / "run" / MODEL_FILE))
    last = load_file(str(tmp_path / "run" / "snapshots" / "step_000004" / MODEL_FILE))
    assert all(torch.equal(final[k], last[k]) for k in final)
    with pytest.raises(ValueError, match="train_episodes_limit"):
        tiny_config(train_episodes_limit=0)


def test_progress_lines_when_the_output_is_not_a_terminal(single: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """To a log file (as `make demo` runs it) the trainer prints lines, not bar redraws: a start line, one every
    PROGRESS_LINE_S with step, loss, samples/s and ETA, the last step's, and a line per validation."""
    import umi_ops.policy.train as train_mod

    monkeypatch.setattr(train_mod, "PROGRESS_LINE_S", 0.0)  # every step
    train(single, tmp_path / "run", tiny_config(max_steps=3, val_every=3), progress=True)
    out = capsys.readouterr()
    lines = out.out.splitlines()
    assert lines[0].startswith("train: step 0/3,") and "training samples" in lines[0]
    steps = [ln for ln in lines if ln.startswith("train: step ") and "samples/s" in ln]
    assert [ln.split()[2] for ln in steps] == ["1/3", "2/3", "3/3"]
    assert "(100 %)" in steps[-1] and "ETA 0s" in steps[-1] and "loss " in steps[-1]
    assert any(ln.startswith("step 3: val loss") and "action error" in ln for ln in lines)
    assert "\r" not in out.out + out.err  # no bar redraws in a log


def test_umi_train_into_the_data_root_is_a_dagster_materialization(
        single: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`umi train` (the console command, as `make demo` runs it) records its checkpoint in Dagster as
    ``trained_checkpoint``, with the loss curve inline; a model field can be overridden from the command line."""
    from dagster import AssetKey
    from typer.testing import CliRunner

    from pipelines.cli import app
    from pipelines.run import instance_for

    root = tmp_path / "umi_data"
    monkeypatch.setenv("UMI_DATA", str(root))
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster_home"))
    args = ["train", "--dataset", str(single), "--out", str(root / "checkpoints" / "mine"), "--max-steps", "2",
            "--batch-size", "4", "--val-every", "2", "--warmup-steps", "1", "--no-progress",
            "--policy-override", "unet_channels=[16,32,64]"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "recorded in Dagster as a materialization of trained_checkpoint (mine)" in res.output
    doc = json.loads((root / "checkpoints" / "mine" / CONFIG_FILE).read_text())
    assert doc["policy"]["unet_channels"] == [16, 32, 64]
    mat = instance_for(root).get_latest_materialization_event(AssetKey("trained_checkpoint"))
    assert mat is not None and mat.asset_materialization is not None
    meta = mat.asset_materialization.metadata
    assert meta["name"].value == "mine" and meta["step"].value == 2 and meta["path"].value == "checkpoints/mine"
    assert "data:image/png;base64," in str(meta["preview"].value)
    bad = CliRunner().invoke(app, [*args[:5], "--policy-override", "unet_channels"])
    assert bad.exit_code == 2 and "expected FIELD=JSON" in bad.output
