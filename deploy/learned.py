"""A trained Diffusion Policy checkpoint (:mod:`umi_ops.policy`) as a deployment policy.

:class:`LearnedRunner` loads a checkpoint folder (``model.safetensors`` + ``config.json`` written by
:func:`umi_ops.policy.train.train`) and the training dataset's ``dataset_info.json`` it names, and turns each
:class:`deploy.controller.Observation` into the model's input exactly as :class:`umi_ops.policy.data.PolicyDataset`
built it from the dataset:

- images: per camera (``camera_keys``, camera ``i`` = robot ``i``'s wrist) the ``To`` raw fisheye frames
  (H, W, 3) uint8 RGB, centre-cropped and resized (:class:`umi_ops.datasets.images.CropResize`), mirror-swapped
  when the dataset was, through the replay buffer's image codec (JPEG by default:
  :func:`umi_ops.datasets.zarr_export.stored_image`), then (n_cams, To, 3, h, w) uint8, as training read them;
- low-dim: :func:`umi_ops.policy.representation.obs_lowdim` of the observation's TCP poses and widths, with
  the episode start (the TCP pose at the episode's first observation) for the ``wrt_start`` rotation.

Observation and action steps are ``policy_dt = down_sample_steps / fps`` seconds apart (the training samples'
step spacing), and the simulated wrist camera renders at the size of the dataset's source videos
(:attr:`LearnedRunner.wrist_size`), so the crop sees the same field of view the demonstrations did. The predicted
action (Ta, 10 * n_robots) becomes an :class:`deploy.controller.ActionChunk` in the checkpoint's action
representation; the controller spaces its steps ``policy_dt / speed`` apart (the rollout has no step spacing of
its own: :func:`deploy.evaluation.controller_config`) and runs ``n_action_steps`` of them between inferences
unless the rollout gives ``steps_per_inference`` (at most the action horizon ``Ta``).

Everything the runner knows of the data comes from the checkpoint's ``config.json`` and the training dataset's
``dataset_info.json`` (step rate, crop, mirror swap, image codec, the source video size, the virtual room), never
from the data root around them; give ``wrist_size`` or ``scene_seed`` to override.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from deploy.controller import ActionChunk, Observation
from deploy.evaluation import PolicyRunner, RolloutConfig
from deploy.sim_world import SimWorld
from deploy.tasks import DeployTask
from umi_ops.datasets.config import DatasetConfig
from umi_ops.datasets.images import ImagePrep
from umi_ops.datasets.zarr_export import stored_image
from umi_ops.policy.checkpoint import load_policy, read_checkpoint_config
from umi_ops.policy.representation import ActionRepr, check_repr, layout, obs_lowdim

__all__ = ["LearnedPolicy", "LearnedRunner", "source_scene_seed", "source_video_size"]

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]
DATASET_INFO = "dataset_info.json"


def source_video_size(dataset_dir: Path | str, info: dict[str, Any] | None = None) -> tuple[int, int]:
    """(width, height) of the demo videos a training dataset's images were cropped from: its
    ``dataset_info.json``'s ``source_video_size`` (written by :func:`umi_ops.datasets.build_dataset`). Raises
    ValueError when it is not recorded (a dataset built before it was, or from videos of several sizes)."""
    dataset_dir = Path(dataset_dir)
    if info is None:
        info = json.loads((dataset_dir / DATASET_INFO).read_text())
    size = info.get("source_video_size")
    if not size:
        raise ValueError(f"{dataset_dir}: the source video size is not recorded in {DATASET_INFO} (videos of several "
                         "sizes, or a dataset built before it was recorded: rebuild it with `umi dataset`); give "
                         "wrist_size=(width, height)")
    return int(size[0]), int(size[1])


def source_scene_seed(dataset_dir: Path | str, info: dict[str, Any] | None = None) -> int | None:
    """The virtual room the dataset's demonstrations were recorded in (``config.scene_seed`` of its
    ``dataset_info.json``, :func:`umi_ops.scenes.virtual_room_seed` at build time), so that a simulated deployment
    happens in the same room (textures, furniture, cup) as the demonstrations; None when it records none."""
    if info is None:
        info = json.loads((Path(dataset_dir) / DATASET_INFO).read_text())
    seed = (info.get("config") or {}).get("scene_seed")
    return None if seed is None else int(seed)


class LearnedPolicy:
    """One episode of a :class:`LearnedRunner`'s policy: ``Observation -> ActionChunk``.

    Keeps the episode state: the episode start pose (each robot's TCP at the first observation) and the
    noise generator (seeded per episode, advancing with each inference)."""

    def __init__(self, runner: LearnedRunner, generator: torch.Generator) -> None:
        self.runner = runner
        self.generator = generator
        self.T_world_start: FloatArray | None = None  # (n_robots, 4, 4), set by the first call
        self.n_calls = 0

    def _check(self, obs: Observation) -> None:
        r = self.runner
        if len(obs.robots) != r.n_robots:
            raise ValueError(f"checkpoint {r.checkpoint_dir}: trained for {r.n_robots} robot(s), the observation "
                             f"has {len(obs.robots)}")
        bad = [i for i, ro in enumerate(obs.robots) if len(ro.frames) != r.obs_horizon]
        if bad:
            raise ValueError(f"checkpoint {r.checkpoint_dir}: needs {r.obs_horizon} observation steps, robot {bad[0]} "
                             f"has {len(obs.robots[bad[0]].frames)}")

    def model_input(self, obs: Observation) -> dict[str, torch.Tensor]:
        """The model's raw input for ``obs``: ``images`` (1, n_cams, To, 3, h, w) uint8 and ``lowdim``
        (1, To, lowdim_dim) float32 (relative to the episode start once the first call fixed it)."""
        self._check(obs)
        r = self.runner
        cams = []
        for c, robot in enumerate(r.camera_robots):
            imgs = []
            for k, f in enumerate(obs.robots[robot].frames):
                img = f.get_image()
                if img is None:
                    raise ValueError(f"camera {c} (robot {robot}) step {k}: the frame carries no image (the world "
                                     "renders no wrist images; a learned policy needs them)")
                imgs.append(stored_image(r.prep(img), r.image_codec, r.jpeg_quality).transpose(2, 0, 1))  # (3, h, w)
            cams.append(np.stack(imgs))  # (To, 3, h, w)
        images = np.stack(cams)[None]  # (1, n_cams, To, 3, h, w)
        T = np.stack([ro.T_world_tcp for ro in obs.robots])  # (n_robots, To, 4, 4)
        w = np.stack([ro.gripper_width for ro in obs.robots])  # (n_robots, To)
        T_start = None
        if r.include_wrt_start:
            T_start = self.T_world_start if self.T_world_start is not None else T[:, -1]
        lowdim = obs_lowdim(T, w, T_start, r.action_repr).astype(np.float32)[None]  # (1, To, D)
        return {"images": torch.from_numpy(np.ascontiguousarray(images)), "lowdim": torch.from_numpy(lowdim)}

    def predict(self, obs: Observation) -> FloatArray:
        """The un-normalized action (Ta, 10 * n_robots) for ``obs`` (advances the episode's noise)."""
        r = self.runner
        if self.T_world_start is None:
            self._check(obs)
            self.T_world_start = np.stack([ro.T_world_tcp[-1] for ro in obs.robots])
        inp = self.model_input(obs)
        with torch.inference_mode():
            a = r.model.predict_action(inp, generator=self.generator, num_inference_steps=r.num_inference_steps)
        self.n_calls += 1
        return np.asarray(a[0].cpu().numpy(), dtype=np.float64)

    def __call__(self, obs: Observation) -> ActionChunk:
        return ActionChunk.from_policy_action(self.predict(obs), obs, self.runner.action_repr)


class LearnedRunner(PolicyRunner):
    """A checkpoint folder as a :class:`deploy.evaluation.PolicyRunner`.

    ``device``: where the model runs; ``num_inference_steps``: DDIM steps (None: the checkpoint's);
    ``seed``: with the episode, seeds the diffusion noise (the same seed and episode give the same actions).
    ``dataset_dir``: the training dataset (None: the one ``config.json`` names); ``scene_seed``: the simulated
    room (None: the training scenes' own, :func:`source_scene_seed`); ``wrist_size``: (width, height)
    of the wrist images (None: the dataset's source video size, :func:`source_video_size`).
    Timing from the checkpoint: ``policy_dt`` = ``down_sample_steps / fps`` of its training samples,
    ``action_horizon`` its ``Ta``, ``steps_per_inference`` its ``n_action_steps``.
    """

    needs_images = True

    def __init__(self, checkpoint_dir: str | Path, device: str | torch.device = "cpu",
                 num_inference_steps: int | None = None, seed: int = 0, *,
                 dataset_dir: str | Path | None = None, wrist_size: tuple[int, int] | None = None,
                 scene_seed: int | None = None) -> None:
        root = Path(checkpoint_dir)
        doc = read_checkpoint_config(root)
        data: dict[str, Any] = doc.get("data") or {}
        if not data:
            raise ValueError(f"checkpoint {root}: config.json has no 'data' section (the training dataset's "
                             "settings); train it with umi_ops.policy.train")
        self.checkpoint_dir = root
        self.name = f"learned:{root.resolve().name}"
        self.model = load_policy(root, device).eval()
        c = self.model.config
        self.device = self.model.device
        self.seed = int(seed)
        if num_inference_steps is not None and not 1 <= num_inference_steps <= c.num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in 1..{c.num_train_timesteps}, got {num_inference_steps}")
        self.num_inference_steps = num_inference_steps
        self.n_robots = c.n_robots
        self.n_cameras = c.n_cameras
        self.obs_horizon = c.obs_horizon
        self.action_horizon = c.action_horizon
        self.steps_per_inference = c.n_action_steps
        self.action_repr: ActionRepr = check_repr(c.action_repr)
        self.include_wrt_start = bool(data.get("include_wrt_start", True))
        keys = [str(k) for k in data.get("camera_keys", [f"camera{i}_rgb" for i in range(c.n_cameras)])]
        if len(keys) != c.n_cameras or not all(k.startswith("camera") and k.endswith("_rgb") and k[6:-4].isdigit()
                                               for k in keys):
            raise ValueError(f"checkpoint {root}: camera_keys {keys} do not name the policy's {c.n_cameras} "
                             "camera(s) as camera<i>_rgb")
        self.camera_robots = [int(k[6:-4]) for k in keys]  # camera c is robot camera_robots[c]'s wrist camera
        if any(i >= c.n_robots for i in self.camera_robots):
            raise ValueError(f"checkpoint {root}: camera_keys {keys} name a camera of no robot ({c.n_robots} robots)")
        lay = layout(c.n_robots, self.action_repr, self.include_wrt_start)
        if lay.obs_dim != c.lowdim_dim or lay.action_dim != c.action_dim:
            raise ValueError(f"checkpoint {root}: the policy's lowdim/action dims {c.lowdim_dim}/{c.action_dim} do "
                             f"not match the layout of {c.n_robots} robot(s) ({lay.obs_dim}/{lay.action_dim})")

        ds_dir = Path(dataset_dir) if dataset_dir is not None else Path(str(data.get("dataset", "")))
        info_path = ds_dir / DATASET_INFO
        if not info_path.is_file():
            raise FileNotFoundError(f"checkpoint {root}: the training dataset's {info_path} is missing (how its "
                                    "images were cropped and mirror-swapped); give dataset_dir")
        info: dict[str, Any] = json.loads(info_path.read_text())
        self.dataset_dir = ds_dir
        build = info.get("config", {})
        h, w = (int(v) for v in data.get("image_hw", info["image_size"]))
        if (int(build.get("image_height", h)), int(build.get("image_width", w))) != (h, w):
            raise ValueError(f"checkpoint {root}: trained on {h}x{w} images, {info_path} says "
                             f"{build.get('image_height')}x{build.get('image_width')}")
        self.image_hw = (h, w)
        self.mirror_swap = bool(build.get("mirror_swap", False))
        self.prep = ImagePrep(w, h, self.mirror_swap, build.get("mirror_polygons"))
        # the replay buffer's image codec: JPEG's loss is part of what the policy was trained on
        self.image_codec = str(build.get("zarr_image_codec", DatasetConfig.zarr_image_codec))
        self.jpeg_quality = int(build.get("jpeg_quality", DatasetConfig.jpeg_quality))

        fps = data.get("fps") or info.get("fps")
        if not fps or float(fps) <= 0:
            raise ValueError(f"checkpoint {root}: no step rate (fps) in its config.json nor in {info_path}")
        self.fps = float(fps)
        self.down_sample_steps = int(data.get("down_sample_steps", 1))
        self.policy_dt = self.down_sample_steps / self.fps  # s between action (and observation) steps
        self.scene_seed = int(scene_seed) if scene_seed is not None else source_scene_seed(ds_dir, info)
        self.wrist_size = ((int(wrist_size[0]), int(wrist_size[1])) if wrist_size is not None
                           else source_video_size(ds_dir, info))

    def _episode_seed(self, world: SimWorld) -> int:
        """Noise seed of one episode: from ``seed`` and the episode's seed, which
        :func:`deploy.evaluation.run_episode` gives arm 0's simulated latencies."""
        return int(np.random.SeedSequence([self.seed, int(world.arms[0].latencies.seed)]).generate_state(1)[0])

    def make(self, task: DeployTask, world: SimWorld, cfg: RolloutConfig) -> tuple[LearnedPolicy, Callable[[], float]]:
        if self.n_robots != task.n_arms or self.n_cameras != task.n_arms:
            raise ValueError(f"checkpoint {self.checkpoint_dir}: trained for {self.n_robots} robot(s) with "
                             f"{self.n_cameras} camera(s), but task {task.name!r} has {task.n_arms} arm(s)")
        self.model.eval()  # centre crop, no augmentation
        gen = torch.Generator(device=self.device).manual_seed(self._episode_seed(world))
        policy = LearnedPolicy(self, gen)
        limit = task.max_duration_s / cfg.run_speed
        return policy, lambda: limit
