"""A learned checkpoint on the simulated arm: a tiny dataset built from MP4s, trained two steps, rolled out
through the latency-matched controller; the model sees the dataset's images and low-dim layout."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from scipy.spatial.transform import Rotation

from deploy.controller import ActionChunk, Observation
from deploy.evaluation import RESULT_COLUMNS, RolloutConfig, results_table, run_episode
from deploy.latency import CalibrationConfig, LatencyCalibration, calibrate_latency
from deploy.learned import LearnedPolicy, LearnedRunner
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from deploy.sim_world import SimWorld
from deploy.tasks import DeployTask, get_deploy_task
from umi_ops import se3
from umi_ops.datasets import DatasetConfig, build_dataset, read_replay_buffer
from umi_ops.datasets.images import CropResize, mirror_masks, mirror_swap
from umi_ops.episodes.cut import EPISODES_SCHEMA, STEPS_SCHEMA
from umi_ops.ingest.videos import VIDEOS_SCHEMA
from umi_ops.policy.train import TrainConfig, train

SOURCE = (160, 120)  # (width, height) of the demo videos
IMAGE = 32  # dataset image size
FPS = 10
LENGTHS = (14, 12)  # steps per episode
TINY = {"encoder_width": 16, "lowdim_embed_dim": 8, "unet_channels": (16, 32), "step_embed_dim": 16}
ROLLOUT = RolloutConfig(task="cup_arrangement", robot="ur5e", speed=2.0, settle_s=0.2)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _write_video(path: Path, n: int, rng: np.random.Generator, fps: int = FPS) -> None:
    """An MP4 of ``n`` frames at SOURCE: a colour gradient whose brightness follows the frame, plus noise."""
    w, h = SOURCE
    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:h, 0:w]
    with av.open(str(path), mode="w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for k in range(n):
            img = np.stack([xx * 200 // w, yy * 200 // h, np.full_like(xx, 10 + 12 * k)], axis=-1)
            img = np.clip(img + rng.integers(0, 30, size=img.shape), 0, 255).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _build(root: Path, scene: str, n_robots: int, *, fps: int = FPS, mirror_swap: bool = True,
           image_codec: Literal["jpeg", "blosc", "none"] = "blosc") -> tuple[Path, pa.Table, pa.Table]:
    """Demo videos and their ``videos`` table under the data root ``root``, episodes near the task's start
    pose at ``fps`` steps per second, and a dataset built from them; returns (dataset folder, steps, videos)."""
    rng = np.random.default_rng(n_robots)
    T0 = get_deploy_task("cup_arrangement").start_pose(0)
    n_frames = sum(LENGTHS)
    vids, video_rows = [], []
    for r in range(n_robots):
        vid = f"{scene}/demo_cam{r}"
        path = root / "sessions" / scene / "raw_videos" / f"demo_cam{r}.mp4"
        _write_video(path, n_frames, rng, fps)
        vids.append(vid)
        video_rows.append({"scene": scene, "video_id": vid, "file_name": path.name, "path": str(path),
                           "width": SOURCE[0], "height": SOURCE[1], "fps": float(fps), "n_frames": n_frames,
                           "role": "demo", "status": "ok"})
    vt = pa.Table.from_pylist(video_rows, schema=VIDEOS_SCHEMA)
    (root / "artifacts" / "video_timestamps" / scene).mkdir(parents=True, exist_ok=True)
    pq.write_table(vt, root / "artifacts" / "video_timestamps" / scene / "videos.parquet")
    eps, steps = [], []
    frame = 0
    for e, n in enumerate(LENGTHS):
        eid = f"{scene}/demo0-{e}"
        t = 1_000_000_000 * (10 * e + 1) + np.arange(n, dtype=np.int64) * (1_000_000_000 // fps)
        eps.append({"scene": scene, "episode_id": eid, "n_grippers": n_robots, "video_ids": ",".join(vids),
                    "start_t_ns": int(t[0]), "end_t_ns": int(t[-1]), "duration_s": (t[-1] - t[0]) * 1e-9,
                    "n_steps": n, "valid": True})
        for k in range(n):
            for r in range(n_robots):
                d = np.array([0.004 * k * (1 - 2 * r), 0.002 * k, -0.003 * k]) + rng.normal(scale=5e-4, size=3)
                T = se3.make_T(Rotation.from_rotvec([0.0, 0.0, 0.01 * k + 0.3 * e]).as_matrix() @ T0[:3, :3],
                               T0[:3, 3] + d + [0.3 * r, 0.0, 0.0])
                row = {"episode_id": eid, "step_idx": k, "robot_idx": r, "t_ns": int(t[k]), "video_id": vids[r],
                       "frame_idx": frame + k, "gripper_width": 0.07 - 0.002 * k}
                row.update({c: float(v[0]) for c, v in se3.pose_columns("tcp", T[None]).items()})
                steps.append(row)
        frame += n
    ds = root / "artifacts" / "training_dataset" / scene
    steps_t = pa.Table.from_pylist(steps, schema=STEPS_SCHEMA)
    build_dataset(pa.Table.from_pylist(eps, schema=EPISODES_SCHEMA), steps_t, vt, ds,
                  DatasetConfig(image_width=IMAGE, image_height=IMAGE, mirror_swap=mirror_swap, export_lerobot=False,
                                zarr_image_codec=image_codec))
    return ds, steps_t, vt


def _train(ds: Path, out: Path, max_steps: int, down_sample_steps: int | None = None) -> Path:
    """A checkpoint of ``ds`` trained ``max_steps`` steps (Ta 8, 6 steps executed) into ``out``."""
    cfg = TrainConfig(max_steps=max_steps, batch_size=4, warmup_steps=1, val_fraction=0.0, checkpoint_every=max_steps,
                      log_every=1, action_horizon=8, n_action_steps=6, down_sample_steps=down_sample_steps,
                      device="cpu", policy_overrides=TINY)
    train(ds, out, cfg, progress=False)
    return out


def _make_checkpoint(root: Path, scene: str, n_robots: int, max_steps: int) -> Path:
    """A dataset built by :func:`_build` (mirror swap on) and a checkpoint trained ``max_steps`` steps."""
    ds, _, _ = _build(root, scene, n_robots)
    return _train(ds, root / "checkpoints" / f"{scene}_ckpt", max_steps)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("umi_data")


@pytest.fixture(scope="module")
def checkpoint(data_root: Path) -> Path:
    return _make_checkpoint(data_root, "tiny", 1, 2)


@pytest.fixture(scope="module")
def calibration() -> LatencyCalibration:
    arm = SimArm(SimArmConfig(robot="ur5e"), SimLatencies())
    arm.connect()
    try:
        return calibrate_latency(arm, config=CalibrationConfig(duration_s=3.0))
    finally:
        arm.close()


class RecordingRunner(LearnedRunner):
    """The learned runner, remembering each episode's policy and every (observation, chunk) it gave."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.policies: list[LearnedPolicy] = []
        self.calls: list[tuple[Observation, ActionChunk]] = []

    def make(self, task: DeployTask, world: SimWorld, cfg: RolloutConfig) -> Any:
        policy, duration = super().make(task, world, cfg)
        self.policies.append(policy)

        def recorded(obs: Observation) -> ActionChunk:
            chunk = policy(obs)
            self.calls.append((obs, chunk))
            return chunk

        return recorded, duration


@pytest.mark.slow
def test_learned_episode(checkpoint: Path, calibration: LatencyCalibration) -> None:
    runner = RecordingRunner(checkpoint, seed=7)
    assert runner.name == f"learned:{checkpoint.name}" and runner.needs_images
    assert runner.obs_horizon == 2 and runner.obs_dt == runner.policy_dt == pytest.approx(1.0 / FPS)
    assert (runner.action_horizon, runner.steps_per_inference) == (8, 6)  # the checkpoint's Ta and n_action_steps
    assert runner.wrist_size == SOURCE  # recorded in the dataset's dataset_info.json
    res = run_episode(ROLLOUT, 0, [calibration], runner)

    row = res.row
    assert set(row) == set(RESULT_COLUMNS) and row["policy"] == runner.name
    assert row["task"] == "cup_arrangement" and row["robot"] == "ur5e" and row["speed"] == 2.0
    assert results_table([row]).num_rows == 1
    assert len(runner.policies) == 1
    policy = runner.policies[0]
    # the controller ran the whole episode: about max_duration / speed / (the checkpoint's 6 steps * 0.1 s / speed)
    # inferences
    assert len(runner.calls) >= 10 and policy.n_calls == len(runner.calls)
    for obs, chunk in runner.calls:
        assert chunk.T_world_tcp.shape == (1, 8, 4, 4) and chunk.width.shape == (1, 8)
        assert np.all(np.isfinite(chunk.T_world_tcp)) and np.all(np.isfinite(chunk.width))

    # what the model sees has the dataset's shapes, and the images are the dataset's crop + mirror swap
    zarr = read_replay_buffer(checkpoint.parent.parent / "artifacts" / "training_dataset" / "tiny" / "replay_buffer.zarr")
    h, w, _ = zarr["data"]["camera0_rgb"].shape[1:]
    first_obs, first_chunk = runner.calls[0]
    inp = policy.model_input(first_obs)
    assert inp["images"].dtype == torch.uint8 and tuple(inp["images"].shape) == (1, 1, 2, 3, h, w)
    assert inp["lowdim"].dtype == torch.float32 and tuple(inp["lowdim"].shape) == (1, 2, 16)
    crop, masks = CropResize(*SOURCE, w, h), mirror_masks(h, w)
    for k, f in enumerate(first_obs.robots[0].frames):
        raw = f.get_image()
        assert raw is not None and raw.shape == (SOURCE[1], SOURCE[0], 3) and raw.dtype == np.uint8
        expect = mirror_swap(crop(raw), *masks).transpose(2, 0, 1)
        assert np.array_equal(inp["images"][0, 0, k].numpy(), expect)
    # the episode start is the first observation's TCP pose, kept for the whole episode
    np.testing.assert_allclose(policy.T_world_start, first_obs.T_world_current)  # type: ignore[arg-type]
    identity6 = np.array([1, 0, 0, 0, 1, 0], dtype=np.float32)
    np.testing.assert_allclose(inp["lowdim"][0, -1, 10:16].numpy(), identity6, atol=1e-6)
    # (an untrained model's rotations are random, so the controller rejected its chunks and the arm stayed:
    # turn the TCP by hand) a later observation's wrt_start rotation is relative to that start, its pose to itself
    turn = se3.make_T(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix(), np.zeros(3))
    r0 = first_obs.robots[0]
    turned = replace(first_obs, robots=(replace(r0, T_world_tcp=r0.T_world_tcp @ turn),))
    low = policy.model_input(turned)["lowdim"][0, -1].numpy()
    np.testing.assert_allclose(low[10:16], turn[:2, :3].reshape(6), atol=1e-6)
    np.testing.assert_allclose(low[:10], [0, 0, 0, *identity6, r0.gripper_width[-1]], atol=1e-6)

    # the same seed and episode give the same first chunk; the noise seed matters
    again = RecordingRunner(checkpoint, seed=7)
    run_episode(ROLLOUT, 0, [calibration], again)
    assert np.array_equal(again.calls[0][1].T_world_tcp, first_chunk.T_world_tcp)
    assert np.array_equal(again.calls[0][1].width, first_chunk.width)
    same = LearnedPolicy(runner, torch.Generator().manual_seed(policy.generator.initial_seed()))
    other = LearnedPolicy(runner, torch.Generator().manual_seed(policy.generator.initial_seed() + 1))
    assert np.array_equal(same(first_obs).T_world_tcp, first_chunk.T_world_tcp)
    assert not np.allclose(other(first_obs).T_world_tcp, first_chunk.T_world_tcp)


def test_robot_count_mismatch_is_refused(data_root: Path, calibration: LatencyCalibration) -> None:
    bimanual = _make_checkpoint(data_root, "tiny_bi", 2, 1)
    runner = LearnedRunner(bimanual)
    assert runner.n_robots == 2 and runner.wrist_size == SOURCE
    with pytest.raises(ValueError, match=r"tiny_bi_ckpt: trained for 2 robot\(s\) with 2 camera\(s\), but task "
                                         r"'cup_arrangement' has 1 arm"):
        run_episode(ROLLOUT, 0, [calibration], runner)


def test_missing_source_size_says_so(checkpoint: Path, tmp_path: Path) -> None:
    ds = checkpoint.parent.parent / "artifacts" / "training_dataset" / "tiny"
    moved = tmp_path / "dataset"
    moved.mkdir()
    info = json.loads((ds / "dataset_info.json").read_text())
    assert info["source_video_size"] == list(SOURCE)  # recorded at build time: deploy reads nothing else
    (moved / "dataset_info.json").write_text(json.dumps({k: v for k, v in info.items() if k != "source_video_size"}))
    with pytest.raises(ValueError, match="source video size is not recorded"):
        LearnedRunner(checkpoint, dataset_dir=moved)
    assert LearnedRunner(checkpoint, dataset_dir=moved, wrist_size=(320, 240)).wrist_size == (320, 240)


def test_the_room_is_the_one_the_demonstrations_were_recorded_in(tmp_path: Path) -> None:
    from deploy.evaluation import ScriptedRunner, world_seed
    from deploy.learned import source_scene_seed
    from umi_ops.scenes import virtual_room_seed

    root = tmp_path / "data"
    assert virtual_room_seed(root, ["a", "b"]) is None  # no virtual session: nothing says which room
    for scene, seed in (("a", 7), ("b", 7)):
        gt = root / "sessions" / scene / "ground_truth"
        gt.mkdir(parents=True)
        (gt / "session.json").write_text(f'{{"seed": {seed}}}')
    assert virtual_room_seed(root, ["a", "a", "b"]) == 7
    (root / "sessions" / "b" / "ground_truth" / "session.json").write_text('{"seed": 8}')
    with pytest.raises(ValueError, match="several rooms"):
        virtual_room_seed(root, ["a", "b"])
    # deploy reads the room the dataset recorded, nothing around it
    assert source_scene_seed(tmp_path, {"config": {"scene_seed": 7}}) == 7
    assert source_scene_seed(tmp_path, {"config": {"scene_seed": None}}) is None

    runner = ScriptedRunner()
    assert world_seed(RolloutConfig(seed=3), runner) == 3  # no room of its own: the run's seed
    runner.scene_seed = 7
    assert world_seed(RolloutConfig(seed=3), runner) == 7  # held-out initial states, the taught room
    assert world_seed(RolloutConfig(seed=3, scene_seed=9), runner) == 9
