"""Read a training-dataset export with the real upstream readers (``make check-exports``).

Runs in the separate environment ``.venv-exports/`` (lerobot 0.4.4, torch 2.14.1, torchcodec, zarr 2,
numcodecs, imagecodecs), never the project's: it imports nothing from this project, only the readers
that a user of the export would use, unmodified.

- LeRobot: ``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=<export>/lerobot)``, offline
  (``HF_HUB_OFFLINE=1``). Totals and fps against ``dataset_info.json``; every frame's
  ``observation.state`` / ``action`` against the exporter's parquet rows and the zarr replay buffer;
  video frames decoded by LeRobot's default backend (torchcodec) at every frame (or, past ``--max-frames``,
  each episode's first and last frame and an even sample) and compared with the replay buffer's images;
  ``delta_timestamps`` as LeRobot's Diffusion Policy asks at 10 Hz (``n_obs_steps=2``, ``horizon=16``), with
  the padding at the episode ends; the reader leaves the export folder as it was.
- UMI: ``replay_buffer.zarr.zip`` with zarr 2's ``ZipStore`` (layout ``data/*``, ``meta/episode_ends``, the
  images' JPEG chunks decoded by imagecodecs' numcodecs codec) and, when ``UMI_SRC`` points at a checkout of
  https://github.com/real-stanford/universal_manipulation_interface, UMI's own ``ReplayBuffer.copy_from_store``
  and ``UmiDataset`` with the settings of README "Use the data elsewhere" (10 Hz: down-sample steps 1,
  observation horizon 2, action horizon 16, latency 0), and one batch from a ``DataLoader``.

Prints a PASS or FAIL line per check and a summary; exits 0 only when every check passed.

    .venv-exports/bin/python benchmarks/check_exports.py [--dataset $UMI_DATA/artifacts/training_dataset/default]
        [--max-frames 3000] [--batch-size 8]
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ["HF_HUB_OFFLINE"] = "1"  # never the network: the export is read from disk
os.environ["HF_DATASETS_OFFLINE"] = "1"
_HF_TMP = tempfile.TemporaryDirectory(prefix="check_exports_hf_")
os.environ.setdefault("HF_DATASETS_CACHE", os.path.join(_HF_TMP.name, "datasets"))
os.environ.setdefault("HF_LEROBOT_HOME", os.path.join(_HF_TMP.name, "lerobot"))

import numpy as np

UMI_REPO = "https://github.com/real-stanford/universal_manipulation_interface"
FPS = 10
N_OBS_STEPS = 2  # LeRobot Diffusion Policy n_obs_steps / UMI low_dim_obs_horizon, img_obs_horizon
HORIZON = 16  # LeRobot Diffusion Policy horizon / UMI action_horizon (this project's recipe)
IMAGE_TOL = 12.0  # max mean absolute difference (0..255) between a decoded video frame and the zarr image
STATE_TOL = 1e-6


class Checks:
    def __init__(self) -> None:
        self.results: list[tuple[str, bool, str]] = []

    def run(self, name: str, fn: Callable[[], str]) -> Any:
        t0 = time.perf_counter()
        try:
            detail = fn()
            ok = True
        except Exception as e:  # noqa: BLE001 - a check that raises has failed; the others still run
            detail = f"{type(e).__name__}: {e}"
            tb = traceback.format_exc().strip().splitlines()
            detail += " | " + " / ".join(line.strip() for line in tb[-4:-1])
            ok = False
        dt = time.perf_counter() - t0
        self.results.append((name, ok, detail))
        print(f"{'PASS' if ok else 'FAIL'} {name} ({dt:.1f} s): {detail}", flush=True)
        return ok

    def note(self, name: str, detail: str) -> None:
        print(f"SKIP {name}: {detail}", flush=True)


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise AssertionError(msg)


def _tree_digest(root: Path) -> dict[str, tuple[int, int]]:
    out: dict[str, tuple[int, int]] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns)
    return out


def _state_from_zarr(data: Any, n_robots: int) -> np.ndarray:
    cols = []
    for i in range(n_robots):
        cols += [np.asarray(data[f"robot{i}_eef_pos"][:]), np.asarray(data[f"robot{i}_eef_rot_axis_angle"][:]),
                 np.asarray(data[f"robot{i}_gripper_width"][:])]
    return np.concatenate(cols, axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------------- zarr 2 / UMI


def check_zip(ck: Checks, root: Path, info: dict[str, Any], ctx: dict[str, Any]) -> None:
    import numcodecs
    import zarr

    zip_path = root / info["paths"].get("zarr_zip", "replay_buffer.zarr.zip")
    n_frames, n_eps, n_robots = info["n_frames"], info["n_episodes"], info["n_robots"]
    h, w = info["image_size"]

    def layout() -> str:
        _require(zarr.__version__.startswith("2."), f"zarr {zarr.__version__} is not zarr 2")
        _require(zip_path.is_file(), f"{zip_path} missing")
        store = zarr.ZipStore(str(zip_path), mode="r")
        try:
            g = zarr.open_group(store, mode="r")
            _require("data" in g and "meta" in g and "episode_ends" in g["meta"], "no data/ or meta/episode_ends")
            ends = np.asarray(g["meta"]["episode_ends"][:])
            _require(ends.dtype == np.int64, f"episode_ends dtype {ends.dtype}")
            _require(len(ends) == n_eps and int(ends[-1]) == n_frames and bool(np.all(np.diff(ends) > 0)),
                     f"episode_ends {ends.tolist()} vs {n_eps} episodes / {n_frames} frames")
            want = set(info["features"])
            have = set(g["data"].array_keys())
            _require(want <= have, f"missing data/ keys {sorted(want - have)}")
            cams = sorted(k for k in have if k.endswith("_rgb"))
            # zarr 2 resolves an array's compressor when it opens the array: register the JPEG codec first
            comp_ids = {k: (json.loads(store[f"data/{k}/.zarray"]).get("compressor") or {}).get("id") for k in cams}
            if "imagecodecs_jpeg" in comp_ids.values() and not _registered("imagecodecs_jpeg"):
                import imagecodecs.numcodecs as icn  # imagecodecs' own numcodecs codecs (what UMI's code copies)

                icn.register_codecs(codecs=["imagecodecs_jpeg"], verbose=False)
            for k, f in info["features"].items():
                a = g["data"][k]
                _require(a.shape == (n_frames, *f["shape"]) and str(a.dtype) == f["dtype"],
                         f"{k}: {a.shape} {a.dtype}, dataset_info says {f}")
            imgs = {}
            for k in cams:
                a = g["data"][k]
                _require(a.chunks == (1, h, w, 3), f"{k} chunks {a.chunks}, want one frame per chunk")
                imgs[k] = np.asarray(a[:])
                _require(imgs[k].shape == (n_frames, h, w, 3), f"{k} decoded {imgs[k].shape}")
            ctx["zarr_state"] = _state_from_zarr(g["data"], n_robots)
            ctx["zarr_images"] = imgs
            ctx["episode_ends"] = ends
            codec = numcodecs.get_codec(_codec_cfg(g["data"][cams[0]]))
            return (f"{zip_path.name}: {n_eps} episodes {np.diff(ends, prepend=0).tolist()}, {n_frames} frames, "
                    f"data/ {len(have)} arrays, cameras {cams} {h}x{w} ({comp_ids[cams[0]]}, decoded by "
                    f"{type(codec).__module__}.{type(codec).__name__})")
        finally:
            store.close()

    ck.run("zarr2.zipstore_layout", layout)

    def same_as_dir() -> str:
        zdir = root / info["paths"].get("zarr", "replay_buffer.zarr")
        if not zdir.is_dir():
            return "no replay_buffer.zarr/ beside the zip (nothing to compare)"
        zs = zarr.ZipStore(str(zip_path), mode="r")
        try:
            a, b = zarr.open_group(zs, mode="r"), zarr.open_group(str(zdir), mode="r")
            n = 0
            for k in a["data"].array_keys():
                if k.endswith("_rgb"):
                    _require(a["data"][k][-1].tobytes() == b["data"][k][-1].tobytes(), f"{k} last frame differs")
                else:
                    _require(np.array_equal(a["data"][k][:], b["data"][k][:]), f"{k} differs")
                n += 1
            _require(np.array_equal(a["meta"]["episode_ends"][:], b["meta"]["episode_ends"][:]), "episode_ends")
            return f"{n} arrays + meta/episode_ends equal to replay_buffer.zarr/"
        finally:
            zs.close()

    ck.run("zarr2.zip_equals_directory", same_as_dir)


def _codec_cfg(arr: Any) -> dict[str, Any]:
    c = arr.compressor
    return c.get_config() if c is not None else {"id": None}


def _registered(codec_id: str) -> bool:
    import numcodecs

    try:
        numcodecs.get_codec({"id": codec_id})
    except (ValueError, KeyError):
        return False
    except TypeError:
        return True
    return True


def _umi_shape_meta(info: dict[str, Any]) -> dict[str, Any]:
    """UMI's task/umi.yaml (umi_bimanual.yaml for two grippers) with README "Use the data elsewhere"'s 10 Hz
    settings: obs/action down_sample_steps 1, horizons 2 / 16, latency steps 0 (dataset_frequeny 0)."""
    h, w = info["image_size"]
    n = info["n_robots"]

    def low(shape: int, **kw: Any) -> dict[str, Any]:
        return {"shape": [shape], "horizon": N_OBS_STEPS, "latency_steps": 0, "down_sample_steps": 1,
                "type": "low_dim", **kw}

    obs: dict[str, Any] = {}
    for i in range(n):
        obs[f"camera{i}_rgb"] = {"shape": [3, h, w], "horizon": N_OBS_STEPS, "latency_steps": 0,
                                 "down_sample_steps": 1, "type": "rgb", "ignore_by_policy": False}
    for i in range(n):
        obs[f"robot{i}_eef_pos"] = low(3)
        obs[f"robot{i}_eef_rot_axis_angle"] = low(6, raw_shape=[3], rotation_rep="rotation_6d")
        obs[f"robot{i}_gripper_width"] = low(1)
        for j in range(n):
            if j != i:
                obs[f"robot{i}_eef_pos_wrt{j}"] = low(3)
                obs[f"robot{i}_eef_rot_axis_angle_wrt{j}"] = low(6)
        obs[f"robot{i}_eef_rot_axis_angle_wrt_start"] = low(6, raw_shape=[3])
    return {"obs": obs, "action": {"shape": [10 * n], "horizon": HORIZON, "latency_steps": 0,
                                   "down_sample_steps": 1, "rotation_rep": "rotation_6d"}}


def check_umi(ck: Checks, root: Path, info: dict[str, Any], ctx: dict[str, Any], batch_size: int) -> None:
    src = os.environ.get("UMI_SRC")
    if not src:
        ck.note("umi.replay_buffer / umi.umi_dataset",
                f"skipped: set UMI_SRC=/path/to/universal_manipulation_interface (git clone {UMI_REPO}) to read "
                "the zip with UMI's own ReplayBuffer and UmiDataset; the zip is still checked with zarr 2 below")
        return
    srcp = Path(src).expanduser().resolve()
    zip_path = root / info["paths"].get("zarr_zip", "replay_buffer.zarr.zip")
    n_frames, n_eps, n_robots = info["n_frames"], info["n_episodes"], info["n_robots"]

    def imports() -> str:
        _require((srcp / "diffusion_policy" / "dataset" / "umi_dataset.py").is_file(),
                 f"UMI_SRC={srcp} has no diffusion_policy/dataset/umi_dataset.py")
        sys.path.insert(0, str(srcp))
        from diffusion_policy.common.replay_buffer import ReplayBuffer
        from diffusion_policy.dataset.umi_dataset import UmiDataset  # registers UMI's imagecodecs codecs

        ctx["umi"] = (ReplayBuffer, UmiDataset)
        try:
            rev = subprocess.run(["git", "-C", str(srcp), "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True, timeout=10, check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            rev = "not a git checkout"
        return f"UMI_SRC={srcp} ({rev}): diffusion_policy.dataset.umi_dataset.UmiDataset imported"

    if not ck.run("umi.import", imports):
        return
    ReplayBuffer, UmiDataset = ctx["umi"]

    def replay_buffer() -> str:
        import zarr

        with zarr.ZipStore(str(zip_path), mode="r") as zs:
            rb = ReplayBuffer.copy_from_store(src_store=zs, store=zarr.MemoryStore())
        _require(rb.n_episodes == n_eps and rb.n_steps == n_frames,
                 f"ReplayBuffer {rb.n_episodes} episodes / {rb.n_steps} steps")
        lens = rb.episode_lengths
        ep0 = rb.get_episode(0)
        _require(len(ep0["robot0_eef_pos"]) == lens[0], "get_episode(0) length")
        st = _state_from_zarr(rb.data, n_robots)
        if "zarr_state" in ctx:
            _require(np.array_equal(st, ctx["zarr_state"]), "low-dim arrays differ from zarr 2's direct read")
        if "zarr_images" in ctx:
            for k, im in ctx["zarr_images"].items():
                got = rb.data[k][[0, n_frames - 1]]
                _require(np.array_equal(got, im[[0, n_frames - 1]]), f"{k} decoded differently")
        ctx["umi_rb"] = rb
        return (f"ReplayBuffer.copy_from_store(zarr.ZipStore) -> {rb.n_episodes} episodes, {rb.n_steps} steps, "
                f"episode lengths {list(map(int, lens))}, keys {sorted(rb.keys())}")

    if not ck.run("umi.replay_buffer", replay_buffer):
        return

    def umi_dataset() -> str:
        import torch

        shape_meta = _umi_shape_meta(info)
        ds = UmiDataset(shape_meta=shape_meta, dataset_path=str(zip_path), cache_dir=None,
                        pose_repr={"obs_pose_repr": "relative", "action_pose_repr": "relative"},
                        action_padding=False, temporally_independent_normalization=False, repeat_frame_prob=0.0,
                        seed=42, val_ratio=0.0, max_duration=None)
        lens = np.diff(np.concatenate([[0], ctx.get("episode_ends", ds.replay_buffer.episode_ends[:])]))
        want = int(sum(max(0, int(n) - (HORIZON - 1)) for n in lens))
        _require(len(ds) == want, f"len(UmiDataset) = {len(ds)}, want {want} (episodes {lens.tolist()}, H {HORIZON})")
        loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)
        batch = next(iter(loader))
        b = min(batch_size, len(ds))
        for k, f in shape_meta["obs"].items():
            want_shape = (b, N_OBS_STEPS, *f["shape"])
            _require(tuple(batch["obs"][k].shape) == want_shape, f"obs {k} {tuple(batch['obs'][k].shape)} != "
                     f"{want_shape}")
            _require(bool(torch.isfinite(batch["obs"][k]).all()), f"obs {k} not finite")
        _require(tuple(batch["action"].shape) == (b, HORIZON, 10 * n_robots), f"action {tuple(batch['action'].shape)}")
        # relative poses: the current step's pose and the first action are the identity in the current TCP frame
        eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
        worst = 0.0
        for i in range(n_robots):
            a = batch["action"][..., 10 * i: 10 * (i + 1)]
            worst = max(worst, float(batch["obs"][f"robot{i}_eef_pos"][:, -1].abs().max()),
                        float(a[:, 0, :3].abs().max()), float((a[:, 0, 3:9] - eye6).abs().max()),
                        float((batch["obs"][f"robot{i}_eef_rot_axis_angle"][:, -1] - eye6).abs().max()))
        _require(worst < 1e-4, f"current pose / first action not the identity (max deviation {worst:.2e})")
        # the gripper widths and images are the replay buffer's, unchanged, at the sampled steps
        rb = ds.replay_buffer
        idx = [int(ds.sampler.indices[j][0]) for j in range(b)]
        first = [int(ds.sampler.indices[j][1]) for j in range(b)]  # the sample's episode start
        for i in range(n_robots):
            gw = np.asarray(rb[f"robot{i}_gripper_width"][:])
            exp = np.stack([gw[[max(c - 1, s), c]] for c, s in zip(idx, first)])
            _require(np.allclose(batch["obs"][f"robot{i}_gripper_width"].numpy(), exp, atol=1e-6), "gripper width")
            exp_a = np.stack([gw[c: c + HORIZON, 0] for c in idx])
            _require(np.allclose(batch["action"][..., 10 * i + 9].numpy(), exp_a, atol=1e-6), "action gripper width")
            cam = np.asarray(rb[f"camera{i}_rgb"][idx[-1]]).astype(np.float32) / 255.0
            got = batch["obs"][f"camera{i}_rgb"][-1, -1].permute(1, 2, 0).numpy()
            _require(np.allclose(got, cam, atol=1e-6), f"camera{i}_rgb differs from the replay buffer")
        act = batch["action"][..., :3]
        return (f"UmiDataset(obs horizon {N_OBS_STEPS}, action horizon {HORIZON}, down-sample 1, latency 0): "
                f"{len(ds)} samples; batch of {b}: "
                + ", ".join(f"{k} {tuple(v.shape)}" for k, v in batch["obs"].items())
                + f", action {tuple(batch['action'].shape)}; relative action position span "
                f"{float(act.abs().max()) * 1000:.1f} mm")

    ck.run("umi.umi_dataset", umi_dataset)


# --------------------------------------------------------------------------------------------- LeRobot


def _read_parquet_frames(lr_root: Path) -> dict[str, np.ndarray]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(glob.glob(str(lr_root / "data" / "chunk-*" / "file-*.parquet")))
    _require(bool(files), f"no data parquet files under {lr_root / 'data'}")
    t = pa.concat_tables([pq.read_table(f) for f in files])
    order = np.argsort(t.column("index").to_numpy())
    out = {}
    for name in ("index", "episode_index", "frame_index", "timestamp", "task_index"):
        out[name] = t.column(name).to_numpy()[order]
    for name in ("observation.state", "action"):
        col = t.column(name).combine_chunks()
        out[name] = np.stack(col.to_numpy(zero_copy_only=False)).astype(np.float32)[order]
    return out


def check_lerobot(ck: Checks, root: Path, info: dict[str, Any], ctx: dict[str, Any], max_frames: int) -> None:
    lr_root = root / info["paths"].get("lerobot", "lerobot")
    n_frames, n_eps, n_robots = info["n_frames"], info["n_episodes"], info["n_robots"]
    repo_id = f"local/{root.name}"
    before = _tree_digest(lr_root) if lr_root.is_dir() else {}

    def load() -> str:
        import lerobot
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(repo_id, root=lr_root)
        m = ds.meta
        _require(m.info["codebase_version"] == "v3.0", f"codebase_version {m.info['codebase_version']}")
        _require(m.fps == info["fps"] == FPS, f"fps {m.fps}, dataset_info {info['fps']}, want {FPS}")
        _require(m.total_episodes == n_eps and ds.num_episodes == n_eps, f"episodes {m.total_episodes}/{n_eps}")
        _require(m.total_frames == n_frames and ds.num_frames == n_frames and len(ds) == n_frames,
                 f"frames {m.total_frames} / len {len(ds)} vs {n_frames}")
        want_cams = [f"observation.images.camera{i}" for i in range(n_robots)]
        _require(sorted(m.video_keys) == want_cams, f"video keys {m.video_keys}")
        lens = [int(m.episodes[e]["length"]) for e in range(n_eps)]
        _require(sum(lens) == n_frames, f"episode lengths {lens}")
        if "episode_ends" in ctx:
            _require(np.array_equal(np.cumsum(lens), ctx["episode_ends"]), "episode lengths differ from the zarr's")
        for k in ("observation.state", "action"):
            s = m.stats[k]
            _require({"min", "max", "mean", "std", "q01", "q99"} <= set(s), f"stats[{k}] has {sorted(s)}")
        ctx["lr_ds"] = ds
        ctx["lr_lens"] = lens
        tasks = list(m.tasks.index)
        return (f"lerobot {lerobot.__version__} LeRobotDataset('{repo_id}', root=...) offline: v3.0, fps {m.fps}, "
                f"{m.total_episodes} episodes {lens}, {m.total_frames} frames, videos {m.video_keys} "
                f"({ds.video_backend}), tasks {tasks}")

    if not ck.run("lerobot.load", load):
        return
    ds = ctx["lr_ds"]
    lens = ctx["lr_lens"]
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(int)

    def lowdim() -> str:
        import torch

        pf = _read_parquet_frames(lr_root)
        _require(np.array_equal(pf["index"], np.arange(n_frames)), "parquet index is not 0..N-1")
        hf = ds.hf_dataset
        got_s = torch.stack(list(hf["observation.state"])).numpy()
        got_a = torch.stack(list(hf["action"])).numpy()
        _require(got_s.shape == (n_frames, 7 * n_robots) and got_a.shape == got_s.shape, f"state {got_s.shape}")
        _require(np.array_equal(got_s, pf["observation.state"]), "observation.state != the exporter's parquet")
        _require(np.array_equal(got_a, pf["action"]), "action != the exporter's parquet")
        ep = torch.stack(list(hf["episode_index"])).numpy()
        fi = torch.stack(list(hf["frame_index"])).numpy()
        ts = torch.stack(list(hf["timestamp"])).numpy()
        want_ep = np.repeat(np.arange(n_eps), lens)
        want_fi = np.concatenate([np.arange(n) for n in lens])
        _require(np.array_equal(ep, want_ep) and np.array_equal(fi, want_fi), "episode_index / frame_index")
        _require(np.allclose(ts, want_fi / FPS, atol=1e-6), "timestamp != frame_index / fps")
        # action is the next step's state; the last step of an episode repeats its own
        nxt = np.concatenate([np.r_[np.arange(s + 1, s + n), s + n - 1] for s, n in zip(starts, lens)])
        _require(np.array_equal(got_a, got_s[nxt]), "action is not the next step's observation.state")
        detail = f"{n_frames} rows: observation.state, action == exporter's parquet; action = next state"
        if "zarr_state" in ctx:
            d = float(np.abs(got_s - ctx["zarr_state"]).max())
            _require(d <= STATE_TOL, f"observation.state vs zarr replay buffer: max |diff| {d:.2e}")
            detail += f"; == zarr eef_pos|rot_axis_angle|gripper_width (max |diff| {d:.1e})"
        # __getitem__ returns the same rows
        for i in sorted({0, n_frames - 1, n_frames // 2}):
            item = ds[i]
            _require(torch.equal(item["observation.state"], torch.from_numpy(got_s[i])), f"ds[{i}] state")
        return detail

    ck.run("lerobot.state_action", lowdim)

    def video() -> str:
        import torch

        if n_frames <= max_frames:
            idx = list(range(n_frames))
            what = "every frame"
        else:
            ends = {int(s) for s in starts} | {int(s + n - 1) for s, n in zip(starts, lens)}
            sample = np.linspace(0, n_frames - 1, max(2, max_frames - len(ends))).round().astype(int)
            idx = sorted(ends | set(sample.tolist()))
            what = f"{len(idx)} frames (each episode's first and last, and an even sample)"
        imgs = ctx.get("zarr_images", {})
        h, w = info["image_size"]
        worst: dict[str, float] = {}
        mean_err: dict[str, list[float]] = {}
        own_best: dict[str, int] = {}
        t0 = time.perf_counter()
        for i in idx:
            item = ds[i]
            for c in range(n_robots):
                k = f"observation.images.camera{c}"
                fr = item[k]
                _require(tuple(fr.shape) == (3, h, w) and fr.dtype == torch.float32, f"{k} {tuple(fr.shape)}")
                key = f"camera{c}_rgb"
                if key in imgs:
                    dec = fr.permute(1, 2, 0).numpy() * 255.0
                    err = float(np.abs(dec - imgs[key][i].astype(np.float32)).mean())
                    mean_err.setdefault(key, []).append(err)
                    worst[key] = max(worst.get(key, 0.0), err)
                    # the right frame, not a neighbour: closer to zarr frame i than to i - 1, i + 1 (same episode)
                    e = int(np.searchsorted(np.cumsum(lens), i, side="right"))
                    nb = [j for j in (i - 1, i + 1) if starts[e] <= j < starts[e] + lens[e]]
                    near = min((float(np.abs(dec - imgs[key][j].astype(np.float32)).mean()) for j in nb),
                               default=np.inf)
                    own_best[key] = own_best.get(key, 0) + int(err <= near)
        dt = time.perf_counter() - t0
        for key, e in worst.items():
            _require(e <= IMAGE_TOL, f"{key}: a decoded frame differs from the zarr image by {e:.1f}/255 on average")
            _require(own_best[key] > len(idx) // 2, f"{key}: only {own_best[key]}/{len(idx)} decoded frames are "
                     "closest to their own zarr image rather than a neighbour's (off by one?)")
        errs = ", ".join(f"{k} mean |diff| {np.mean(v):.2f}/255 (worst frame {worst[k]:.2f}), closest to their own "
                         f"frame rather than a neighbour {own_best[k]}/{len(idx)}" for k, v in mean_err.items())
        return (f"{what} decoded with {ds.video_backend} ({len(idx) / dt:.0f} frames/s) within tolerance_s "
                f"{ds.tolerance_s}; vs the zarr images: {errs or 'no zarr to compare'}")

    ck.run("lerobot.video_frames", video)

    def delta() -> str:
        import torch
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        obs_d = [i / FPS for i in range(1 - N_OBS_STEPS, 1)]
        act_d = [i / FPS for i in range(1 - N_OBS_STEPS, 1 - N_OBS_STEPS + HORIZON)]
        dts = {"observation.state": obs_d, "action": act_d}
        for c in range(n_robots):
            dts[f"observation.images.camera{c}"] = obs_d
        dd = LeRobotDataset(repo_id, root=lr_root, delta_timestamps=dts)
        s_all = torch.stack(list(dd.hf_dataset["observation.state"]))
        a_all = torch.stack(list(dd.hf_dataset["action"]))
        h, w = info["image_size"]
        checked = 0
        for e, (s, n) in enumerate(zip(starts, lens)):
            for j in sorted({int(s), int(s + 1), int(s + n // 2), int(s + n - 1)} & set(range(s, s + n))):
                item = dd[j]
                _require(tuple(item["observation.state"].shape) == (N_OBS_STEPS, 7 * n_robots), "state shape")
                _require(tuple(item["action"].shape) == (HORIZON, 7 * n_robots), "action shape")
                q_obs = [j + k for k in range(1 - N_OBS_STEPS, 1)]
                q_act = [j + k for k in range(1 - N_OBS_STEPS, 1 - N_OBS_STEPS + HORIZON)]
                pad_o = torch.tensor([not s <= q < s + n for q in q_obs])
                pad_a = torch.tensor([not s <= q < s + n for q in q_act])
                _require(torch.equal(item["observation.state_is_pad"], pad_o), f"ep {e} frame {j}: state padding")
                _require(torch.equal(item["action_is_pad"], pad_a), f"ep {e} frame {j}: action padding")
                clamp_o = [min(max(q, s), s + n - 1) for q in q_obs]
                clamp_a = [min(max(q, s), s + n - 1) for q in q_act]
                _require(torch.equal(item["observation.state"], s_all[clamp_o]), f"ep {e} frame {j}: state values")
                _require(torch.equal(item["action"], a_all[clamp_a]), f"ep {e} frame {j}: action values")
                for c in range(n_robots):
                    k = f"observation.images.camera{c}"
                    _require(tuple(item[k].shape) == (N_OBS_STEPS, 3, h, w), f"{k} {tuple(item[k].shape)}")
                    _require(bool(item[f"{k}_is_pad"].eq(pad_o).all()), f"{k} padding")
                    # the stacked frames are the single-frame reads at the (clamped) steps
                    for t, q in enumerate(clamp_o):
                        _require(torch.allclose(item[k][t], ds[q][k], atol=1e-6), f"{k} step {t} != frame {q}")
                checked += 1
        return (f"Diffusion Policy at {FPS} Hz (n_obs_steps {N_OBS_STEPS}, horizon {HORIZON}): delta_timestamps "
                f"obs {obs_d}, action {act_d[0]}..{act_d[-1]} s; {checked} items at episode starts, middles and "
                "ends: shapes, *_is_pad and clamped values right")

    ck.run("lerobot.delta_timestamps", delta)

    def untouched() -> str:
        after = _tree_digest(lr_root)
        added = sorted(set(after) - set(before))
        changed = sorted(k for k in before if k in after and after[k] != before[k])
        _require(not added and not changed and set(after) == set(before),
                 f"reader changed the export: added {added[:5]}, changed {changed[:5]}")
        h = hashlib.sha1(json.dumps(sorted(after.items())).encode()).hexdigest()[:10]
        return f"{len(after)} files in lerobot/ unchanged by the reader (listing {h})"

    ck.run("lerobot.export_untouched", untouched)


def main(argv: list[str] | None = None) -> int:
    default = Path(os.environ.get("UMI_DATA", "umi_data")) / "artifacts" / "training_dataset" / "default"
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=default, help=f"export folder (default {default})")
    ap.add_argument("--max-frames", type=int, default=3000,
                    help="decode every video frame up to this many frames, else each episode's ends and a sample")
    ap.add_argument("--batch-size", type=int, default=8, help="UmiDataset batch size")
    args = ap.parse_args(argv)
    root = args.dataset.expanduser().resolve()
    info_path = root / "dataset_info.json"
    if not info_path.is_file():
        print(f"FAIL dataset: no {info_path} (build one with `make demo` or `umi dataset`, or pass --dataset)")
        return 1
    info = json.loads(info_path.read_text())
    print(f"export {root}: {info['n_episodes']} episodes, {info['n_frames']} frames, {info['fps']} Hz, "
          f"{info['n_robots']} robot(s), images {info['image_size']}", flush=True)
    ck = Checks()
    ctx: dict[str, Any] = {}
    check_umi_first = bool(os.environ.get("UMI_SRC"))
    if check_umi_first:  # UMI's import registers its own copy of imagecodecs' JPEG codec: let the zip check use it
        check_umi(ck, root, info, ctx, args.batch_size)
    check_zip(ck, root, info, ctx)
    if not check_umi_first:
        check_umi(ck, root, info, ctx, args.batch_size)
    elif "umi_rb" in ctx and "zarr_state" in ctx:
        ck.run("umi.replay_buffer_vs_zarr2", lambda: _cmp_rb(ctx, info["n_robots"]))
    check_lerobot(ck, root, info, ctx, args.max_frames)
    n_fail = sum(not ok for _, ok, _ in ck.results)
    print(f"check_exports: {len(ck.results) - n_fail} passed, {n_fail} failed")
    return 0 if n_fail == 0 and ck.results else 1


def _cmp_rb(ctx: dict[str, Any], n_robots: int) -> str:
    st = _state_from_zarr(ctx["umi_rb"].data, n_robots)
    _require(np.array_equal(st, ctx["zarr_state"]), "UMI ReplayBuffer low-dim arrays != zarr 2's direct read")
    for k, im in ctx["zarr_images"].items():
        _require(np.array_equal(ctx["umi_rb"].data[k][:], im), f"{k} differs")
    return "UMI's ReplayBuffer (in memory) equals zarr 2's direct read of the zip, images included"


if __name__ == "__main__":
    sys.exit(main())
