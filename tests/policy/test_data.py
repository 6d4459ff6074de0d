"""PolicyDataset over a synthetic replay buffer, the episode split, and the normalizer."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

from tests.fixtures.synthetic import smooth_lowdim
from umi_ops.datasets.zarr_export import ReplayBufferWriter
from umi_ops.policy.data import PolicyDataConfig, PolicyDataset, dataset_stats_for_normalizer, split_episodes
from umi_ops.policy.normalizer import Normalizer, RangeFitter, fit_normalizer, images_to_float
from umi_ops.policy.representation import layout

HW = (12, 16)
EPISODES = (7, 5, 9)


def write_dataset(root: Path, n_robots: int, lengths: tuple[int, ...] = EPISODES, codec: str = "blosc",
                  seed: int = 0) -> dict[str, np.ndarray]:
    """A replay buffer of smooth random trajectories; camera ``c`` frame ``n`` has red = n, green = c.
    Returns every array written, concatenated."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    w = ReplayBufferWriter(root / "replay_buffer.zarr", n_robots, HW, image_codec=codec,
                           attrs={"umi_ops": {"fps": 10, "n_robots": n_robots}})
    out: dict[str, list[np.ndarray]] = {}
    n0 = 0
    for n in lengths:
        low = smooth_lowdim(rng, n, n_robots)
        w.begin_episode(n, low)
        for c in range(n_robots):
            frames = np.zeros((n, *HW, 3), dtype=np.uint8)
            frames[..., 0] = (n0 + np.arange(n))[:, None, None] % 256
            frames[..., 1] = 40 * c
            w.write_images(c, 0, frames)
            out.setdefault(f"camera{c}_rgb", []).append(frames)
        w.end_episode()
        for k, v in low.items():
            out.setdefault(k, []).append(v)
        n0 += n
    return {k: np.concatenate(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("single")
    return root, write_dataset(root, 1)


@pytest.fixture(scope="module")
def bimanual(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("bimanual")
    return root, write_dataset(root, 2, seed=1)


def episode_bounds(lengths: tuple[int, ...] = EPISODES) -> list[tuple[int, int]]:
    ends = np.cumsum(lengths)
    return [(int(e - n), int(e)) for n, e in zip(lengths, ends, strict=True)]


def mat(pos: np.ndarray, rv: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rv.astype(np.float64)).as_matrix()
    T[:3, 3] = pos
    return T


def expected_sample(arrays: dict[str, np.ndarray], n_robots: int, t: int, start: int, end: int, To: int,
                    Ta: int, s: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Independent recomputation, one step at a time, of the relative lowdim and action of step ``t``."""
    obs_idx = [min(max(t - (To - 1 - k) * s, start), end - 1) for k in range(To)]
    act_idx = [min(t + k * s, end - 1) for k in range(Ta)]

    def T(i: int, n: int) -> np.ndarray:
        return mat(arrays[f"robot{i}_eef_pos"][n].astype(np.float64), arrays[f"robot{i}_eef_rot_axis_angle"][n])

    def p9(M: np.ndarray) -> list[float]:
        return [*M[:3, 3], *M[0, :3], *M[1, :3]]

    rows = []
    for n in obs_idx:
        row: list[float] = []
        for i in range(n_robots):
            row += p9(np.linalg.inv(T(i, t)) @ T(i, n))
            row.append(float(arrays[f"robot{i}_gripper_width"][n, 0]))
            sp = arrays[f"robot{i}_demo_start_pose"][t]
            row += p9(np.linalg.inv(mat(sp[:3], sp[3:])) @ T(i, n))[3:]
            for j in range(n_robots):
                if j != i:
                    row += p9(np.linalg.inv(T(j, t)) @ T(i, n))
        rows.append(row)
    acts = []
    for n in act_idx:
        a: list[float] = []
        for i in range(n_robots):
            a += p9(np.linalg.inv(T(i, t)) @ T(i, n))
            a.append(float(arrays[f"robot{i}_gripper_width"][n, 0]))
        acts.append(a)
    return np.array(rows), np.array(acts)


# ------------------------------------------------------------------------------------------- split

def test_split_is_deterministic_disjoint_and_complete() -> None:
    a = split_episodes(20, 0.2, seed=3)
    assert a == split_episodes(20, 0.2, seed=3)
    train, val = a
    assert len(val) == 4 and sorted(train + val) == list(range(20)) and not set(train) & set(val)
    assert split_episodes(20, 0.2, seed=4) != a
    assert len(split_episodes(3, 0.01)[1]) == 1  # at least one validation episode
    assert split_episodes(2, 0.9)[0] != []  # at least one training episode
    assert split_episodes(5, 0.0) == ([0, 1, 2, 3, 4], [])
    assert split_episodes(1, 0.5) == ([0], [])
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(5, 1.0)


# ------------------------------------------------------------------------------------------- dataset

@pytest.mark.parametrize("which", ["single", "bimanual"])
def test_sample_shapes_and_dtypes(which: str, request: pytest.FixtureRequest) -> None:
    root, _ = request.getfixturevalue(which)
    n_robots = 1 if which == "single" else 2
    ds = PolicyDataset(root)
    assert len(ds) == sum(EPISODES)  # every step, padded at the ends
    assert ds.n_robots == n_robots and ds.fps == 10.0
    assert ds.camera_keys == tuple(f"camera{i}_rgb" for i in range(n_robots))
    s = ds[3]
    assert set(s) == {"images", "lowdim", "action"}
    assert s["images"].dtype == torch.uint8 and s["images"].shape == (n_robots, 2, 3, *HW)
    assert s["lowdim"].dtype == torch.float32 and s["lowdim"].shape == (2, layout(n_robots).obs_dim)
    assert s["action"].dtype == torch.float32 and s["action"].shape == (16, 10 * n_robots)
    assert (ds.obs_dim, ds.action_dim) == ((16, 10) if n_robots == 1 else (50, 20))


@pytest.mark.parametrize("which", ["single", "bimanual"])
def test_lowdim_equals_a_recomputation_from_the_zarr_arrays(which: str, request: pytest.FixtureRequest) -> None:
    root, arrays = request.getfixturevalue(which)
    n_robots = 1 if which == "single" else 2
    cfg = PolicyDataConfig(obs_horizon=3, action_horizon=4, down_sample_steps=2)
    ds = PolicyDataset(root, cfg)
    k = 0
    for start, end in episode_bounds():
        for t in range(start, end):
            s = ds[k]
            lowdim, action = expected_sample(arrays, n_robots, t, start, end, 3, 4, 2)
            np.testing.assert_allclose(s["lowdim"].numpy(), lowdim, atol=2e-6)
            np.testing.assert_allclose(s["action"].numpy(), action, atol=2e-6)
            k += 1
    # batched low-dim arrays equal the per-sample ones
    lowdim_b, action_b = ds.lowdim_arrays(np.arange(len(ds)))
    np.testing.assert_array_equal(lowdim_b[5], ds[5]["lowdim"].numpy())
    np.testing.assert_array_equal(action_b[-1], ds[len(ds) - 1]["action"].numpy())


def test_padding_at_episode_ends(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, arrays = single
    ds = PolicyDataset(root, PolicyDataConfig(obs_horizon=2, action_horizon=16))
    (s0, e0), (s1, _), _ = episode_bounds()
    obs_i, act_i = ds.step_indices(0)
    assert obs_i.tolist() == [s0, s0]  # before the first step: the first step repeated
    assert act_i.tolist() == list(range(s0, e0)) + [e0 - 1] * (16 - (e0 - s0))  # past the last: the last
    first = ds[0]
    np.testing.assert_allclose(first["lowdim"][0].numpy(), first["lowdim"][1].numpy())
    last = ds[e0 - 1]  # last step of episode 0: every action step is the current one = identity
    np.testing.assert_allclose(last["action"][:, :3].numpy(), 0, atol=1e-6)
    np.testing.assert_allclose(last["action"][:, 3:9].numpy(), np.tile([1, 0, 0, 0, 1, 0], (16, 1)), atol=1e-6)
    assert np.all(last["action"][:, 9].numpy() == arrays["robot0_gripper_width"][e0 - 1, 0])
    assert ds.step_indices(e0)[0].tolist() == [s1, s1]  # next episode's first sample does not reach back
    # images are padded the same way: red channel = replay-buffer step index
    assert first["images"][0, :, 0, 0, 0].tolist() == [s0, s0]


def test_no_action_padding_skips_the_tail(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = single
    ds = PolicyDataset(root, PolicyDataConfig(action_horizon=4, action_padding=False))
    assert len(ds) == sum(n - 3 for n in EPISODES)
    for k in range(len(ds)):
        _, act = ds.step_indices(k)
        assert np.all(np.diff(act) == 1)


def test_images_are_the_observation_frames(bimanual: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, arrays = bimanual
    ds = PolicyDataset(root, PolicyDataConfig(obs_horizon=3, down_sample_steps=2))
    for k in (0, 4, 10, len(ds) - 1):
        obs_i, _ = ds.step_indices(k)
        img = ds[k]["images"].numpy()
        for c in range(2):
            for j, n in enumerate(obs_i):
                np.testing.assert_array_equal(img[c, j], arrays[f"camera{c}_rgb"][n].transpose(2, 0, 1))


def test_decodes_only_the_frames_a_sample_needs(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = single
    ds = PolicyDataset(root)
    assert ds._images is None  # nothing opened before the first sample

    class Counting:
        def __init__(self, arr: Any) -> None:
            self.arr = arr
            self.keys: list[Any] = []

        def __getitem__(self, key: Any) -> Any:
            self.keys.append(key)
            return self.arr[key]

    real = ds._image_arrays()
    spy = Counting(real["camera0_rgb"])
    ds._images = {"camera0_rgb": spy}
    ds[5]
    assert spy.keys == [4, 5]  # one integer index per observation step, no slices of the whole array
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._images is None and len(clone) == len(ds)


def test_episode_subset(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = single
    ds = PolicyDataset(root, episodes=[2, 0])
    assert len(ds) == EPISODES[2] + EPISODES[0]
    (s0, e0), _, (s2, e2) = episode_bounds()
    cur = [int(ds.step_indices(k)[0][-1]) for k in range(len(ds))]
    assert sorted(cur) == list(range(s0, e0)) + list(range(s2, e2))
    with pytest.raises(ValueError, match="out of range"):
        PolicyDataset(root, episodes=[3])


@pytest.mark.parametrize("workers", [0, 2])
def test_dataloader_default_collate(single: tuple[Path, dict[str, np.ndarray]], workers: int) -> None:
    root, _ = single
    ds = PolicyDataset(root, PolicyDataConfig(action_repr="delta"))
    dl = DataLoader(ds, batch_size=4, num_workers=workers, shuffle=False)
    batches = list(dl)
    assert sum(len(b["images"]) for b in batches) == len(ds)
    b = batches[1]
    assert b["images"].shape == (4, 1, 2, 3, *HW) and b["lowdim"].shape == (4, 2, 16) and b["action"].shape == (4, 16, 10)
    np.testing.assert_array_equal(b["action"][2].numpy(), ds[6]["action"].numpy())
    np.testing.assert_array_equal(b["images"][0].numpy(), ds[4]["images"].numpy())


def test_jpeg_dataset_reads(tmp_path: Path) -> None:
    write_dataset(tmp_path, 1, lengths=(4,), codec="jpeg")
    img = PolicyDataset(tmp_path, PolicyDataConfig(action_horizon=2))[2]["images"].numpy()
    assert img.shape == (1, 2, 3, *HW)
    assert abs(int(img[0, 1, 0].mean()) - 2) <= 2  # red = step index, up to JPEG error


def test_config_is_validated(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    with pytest.raises(ValueError, match="obs_horizon must be an int >= 1, got 0"):
        PolicyDataConfig(obs_horizon=0)
    with pytest.raises(ValueError, match="action representation"):
        PolicyDataConfig(action_repr="velocity")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no image array"):
        PolicyDataset(single[0], PolicyDataConfig(camera_keys=("camera5_rgb",)))
    with pytest.raises(FileNotFoundError, match="replay_buffer.zarr"):
        PolicyDataset(single[0] / "nowhere")


# ------------------------------------------------------------------------------------------- normalizer

def random_batches(rng: np.random.Generator, lay: Any, n: int = 5) -> list[dict[str, np.ndarray]]:
    return [{"lowdim": rng.normal(loc=0.3, scale=0.1, size=(8, 2, lay.obs_dim)),
             "action": rng.normal(loc=-0.2, scale=0.05, size=(8, 16, lay.action_dim))} for _ in range(n)]


def test_normalizer_maps_fitted_data_to_unit_range_and_back() -> None:
    lay = layout(2)
    batches = random_batches(np.random.default_rng(0), lay)
    norm = fit_normalizer(batches, lay)
    for key, dim in (("lowdim", lay.obs_dim), ("action", lay.action_dim)):
        x = torch.from_numpy(np.concatenate([b[key] for b in batches]).reshape(-1, dim)).float()
        y = norm.normalize(key, x)  # type: ignore[arg-type]
        rot = np.array([k == "rot6d" for k in lay.kinds("obs" if key == "lowdim" else "action")])
        ranged = y[:, ~rot]
        assert float(ranged.min()) >= -1 - 1e-5 and float(ranged.max()) <= 1 + 1e-5
        np.testing.assert_allclose(ranged.min(0).values.numpy(), -1, atol=1e-5)
        np.testing.assert_allclose(ranged.max(0).values.numpy(), 1, atol=1e-5)
        np.testing.assert_array_equal(y[:, rot].numpy(), x[:, rot].numpy())  # rotations untouched
        np.testing.assert_allclose(norm.unnormalize(key, y).numpy(), x.numpy(), atol=1e-6)  # type: ignore[arg-type]
        x64 = x.double()
        np.testing.assert_allclose(norm.unnormalize(key, norm.normalize(key, x64)).numpy(),  # type: ignore[arg-type]
                                   x64.numpy(), atol=1e-12)


def test_normalizer_constant_dimension_is_safe() -> None:
    lay = layout(1)
    fit = RangeFitter(lay)
    low = np.random.default_rng(1).normal(size=(10, 2, lay.obs_dim))
    low[..., 0] = 0.25  # a constant position dimension
    fit.update({"lowdim": low, "action": np.random.default_rng(2).normal(size=(10, 16, lay.action_dim))})
    norm = fit.normalizer()
    y = norm.normalize("lowdim", torch.from_numpy(low))
    assert torch.isfinite(y).all()
    np.testing.assert_allclose(y[..., 0].numpy(), 0.0, atol=1e-7)
    np.testing.assert_allclose(norm.unnormalize("lowdim", y).numpy(), low, atol=1e-6)


def test_normalizer_state_dict_round_trip(tmp_path: Path) -> None:
    lay = layout(1)
    norm = fit_normalizer(random_batches(np.random.default_rng(3), lay), lay)
    sd = norm.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    assert set(sd) == {f"{k}_{f}" for k in ("lowdim", "action") for f in ("scale", "offset", "min", "max")}
    save_file(dict(sd), str(tmp_path / "n.safetensors"))
    back = Normalizer.from_state_dict(load_file(str(tmp_path / "n.safetensors")))
    x = torch.randn(3, 16, lay.action_dim)
    assert torch.equal(back.normalize("action", x), norm.normalize("action", x))
    # as a submodule of a model, keys carry a prefix
    model = torch.nn.Module()
    model.normalizer = norm
    back2 = Normalizer.from_state_dict({k.removeprefix("normalizer."): v for k, v in model.state_dict().items()})
    assert torch.equal(back2.unnormalize("action", x), norm.unnormalize("action", x))
    with pytest.raises(ValueError, match="lack"):
        Normalizer.from_state_dict({"lowdim_scale": torch.ones(3)})


def test_dataset_stats_for_normalizer(bimanual: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = bimanual
    ds = PolicyDataset(root)
    norm = dataset_stats_for_normalizer(ds, batch_size=7)
    assert norm.dim("lowdim") == ds.obs_dim and norm.dim("action") == ds.action_dim
    batch = next(iter(DataLoader(ds, batch_size=len(ds))))
    out = norm.normalize_batch(batch)
    assert out["images"].dtype == torch.float32 and float(out["images"].max()) <= 1.0
    for key, lay_key in (("lowdim", "obs"), ("action", "action")):
        rot = np.array([k == "rot6d" for k in ds.layout.kinds(lay_key)])  # type: ignore[arg-type]
        y = out[key][..., ~rot]
        assert float(y.min()) >= -1 - 1e-5 and float(y.max()) <= 1 + 1e-5
        assert float(y.min()) <= -1 + 1e-5  # fitted over exactly these samples
        torch.testing.assert_close(out[key][..., rot], batch[key][..., rot])
    assert torch.equal(images_to_float(torch.full((2,), 255, dtype=torch.uint8)), torch.ones(2))


def test_image_cache_gives_the_decoded_frames(single: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = single
    plain = PolicyDataset(root, episodes=[2, 0])
    cached = PolicyDataset(root, episodes=[2, 0], cache_bytes=1 << 30)
    too_small = PolicyDataset(root, episodes=[2, 0], cache_bytes=cached.cached_bytes_needed() - 1)
    for i in (0, 3, len(plain) - 1):
        np.testing.assert_array_equal(cached.images(i), plain.images(i))
        np.testing.assert_array_equal(too_small.images(i), plain.images(i))
    assert cached._cache is not None and too_small._cache is None  # over budget: decoded per sample
    H, W = plain.image_hw
    assert cached.cached_bytes_needed() == (EPISODES[2] + EPISODES[0]) * H * W * 3
    clone = pickle.loads(pickle.dumps(cached))
    assert clone._cache is None  # rebuilt in the process that reads it
    np.testing.assert_array_equal(clone.images(1), plain.images(1))
