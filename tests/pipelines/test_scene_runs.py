"""Scenes through Dagster end to end: `umi run`, the catalog, incremental partitions, determinism."""

from __future__ import annotations

import hashlib
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from tests.fixtures.sessions import artifact_digests as _digests
from umi_ops.catalog import query


def _root_with(session, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A data root whose scene ``first`` is a copy of ``session``; UMI_DATA and DAGSTER_HOME point there."""
    root = tmp_path / "umi_data"
    shutil.copytree(session.scene_dir, root / "sessions" / "first")
    monkeypatch.setenv("UMI_DATA", str(root))
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster_home"))
    return root


@pytest.fixture()
def data_root(tmp_path: Path, tiny_session, monkeypatch: pytest.MonkeyPatch) -> Path:
    return _root_with(tiny_session, tmp_path, monkeypatch)


@pytest.fixture()
def slam_root(tmp_path: Path, slam_session, monkeypatch: pytest.MonkeyPatch) -> Path:
    return _root_with(slam_session, tmp_path, monkeypatch)


@pytest.fixture()
def fault_root(tmp_path: Path, fault_session, monkeypatch: pytest.MonkeyPatch) -> Path:
    return _root_with(fault_session, tmp_path, monkeypatch)


def test_umi_run_scene_then_sql(fault_root: Path) -> None:
    """The whole chain through Dagster on a small virtual session with planted faults: ingest, markers,
    map, localization, episodes with kinematic feasibility, the catalog, the training dataset."""
    data_root = fault_root
    runner = CliRunner()
    r = runner.invoke(app, ["run", "first"])
    assert r.exit_code == 0, r.output
    assert "first: ok" in r.output
    # progress as people read it: a line per stage and per video, none of Dagster's own log lines
    for stage in ("video_timestamps", "tag_detections", "scene_map", "localized_trajectories", "filtered_episodes"):
        assert f"first | {stage}: started" in r.output and re.search(rf"first \| {stage}: done in \d+ s", r.output)
    assert re.search(r"first \| localized_trajectories: localized \S+ \(1/3 videos\)", r.output), r.output
    assert "first | scene_job done in" in r.output and "catalog | episode_catalog: done in" in r.output
    assert "STEP_START" not in r.output and "RUN_SUCCESS" not in r.output
    _, rows = query(data_root, "SELECT role, count(*) FROM videos GROUP BY role ORDER BY role")
    assert rows == [("demo", 3), ("gripper_calibration", 1), ("mapping", 1)]
    _, n_imu = query(data_root, "SELECT count(*) FROM imu")
    assert n_imu[0][0] > 1000
    # The marker stage ran too: one calibration row per gripper (ok, or an error with its reason), a picture.
    _, cal = query(data_root, "SELECT gripper_id, status, reason FROM gripper_calibrations")
    assert len(cal) == 1 and cal[0][0] == 0 and (cal[0][1] == "ok" or cal[0][2])
    assert (data_root / "artifacts" / "pictures" / "first_markers.png").stat().st_size > 10_000
    # umi view: the first episode as one self-contained page, a frame per step, the path and the verdict.
    _, eps = query(data_root, "SELECT episode_id, n_steps FROM episodes WHERE scene = 'first' AND valid ORDER BY n_steps DESC")
    assert eps[0][1] > 0
    page = CliRunner().invoke(app, ["view", str(eps[0][0]), "--out", str(data_root / "view.html")])
    assert page.exit_code == 0, page.output
    text = (data_root / "view.html").read_text()
    assert text.count("data:image/jpeg;base64,") == eps[0][1] and "TCP path in the scene map" in text
    assert "<script src=" not in text and "verdict" in text  # nothing fetched from the network
    missing = CliRunner().invoke(app, ["view", "first:NOPE-0"])
    assert missing.exit_code == 2 and "no episode 'first:NOPE-0'" in missing.output
    s = runner.invoke(app, ["sql", "SELECT role, count(*) AS n FROM videos GROUP BY role ORDER BY role"])
    assert s.exit_code == 0 and "gripper_calibration" in s.output
    sc = runner.invoke(app, ["scenes"])
    assert sc.exit_code == 0 and "first" in sc.output and "ingested" in sc.output
    # SLAM: a metric map, and every demo frame with a state; most of them kept.
    _, m = query(data_root, "SELECT status, n_registered, tag_views FROM scene_maps")
    assert m[0][0] == "ok" and m[0][1] > 10 and m[0][2] >= 2
    _, st = query(data_root, "SELECT state, count(*) FROM trajectories GROUP BY state")
    counts = dict(st)  # type: ignore[arg-type]
    assert set(counts) <= {"tracked", "inertial", "lost"} and counts.get("tracked", 0) > 300
    _, loc = query(data_root, "SELECT file_name, kept_fraction, csv_path FROM localization ORDER BY file_name")
    assert [x[0] for x in loc] == ["GH010003.MP4", "GH010004.MP4", "GH010005.MP4"]
    assert loc[0][1] > 0.95 and loc[1][1] > 0.95 and Path(str(loc[0][2])).exists()
    assert (data_root / "artifacts" / "pictures" / "first_map.png").stat().st_size > 10_000
    assert (data_root / "artifacts" / "pictures" / "first_slam_errors.png").exists()
    _check_planted_faults(data_root)
    # The training dataset: the valid episodes that the UR5e can follow, read back against the steps.
    d = runner.invoke(app, ["dataset", "--where", "feasible_ur5e"])
    assert d.exit_code == 0, d.output
    _check_dataset(data_root)
    _check_training(data_root)


def _check_planted_faults(data_root: Path) -> None:
    """Every demo is a valid episode or has a stated reason; the planted faults are rejected for theirs."""
    _, eps = query(data_root, "SELECT video_ids, episode_id, valid, reject_reason, duration_s, feasible_ur5e, "
                              "infeasible_reason_ur5e, feasible_franka, infeasible_reason_franka, start_t_ns "
                              "FROM episodes ORDER BY video_ids, start_t_ns")
    by: dict[str, list[tuple]] = {}
    for e in eps:
        by.setdefault(str(e[0]).split("/")[-1], []).append(e)
    assert sorted(by) == ["GH010003", "GH010004", "GH010005"]
    assert all(e[2] or e[3] for e in eps)  # valid, or a reason
    # Demo 0: one valid episode over (nearly) the whole video.
    (e0,) = by["GH010003"]
    assert e0[2] and e0[4] > 8.0
    # Demo 1 reaches 1 m away at its end: valid data, but no robot can follow it, for the reach.
    (e1,) = by["GH010004"]
    assert e1[2] and e1[5] is False and e1[7] is False
    assert "reach" in str(e1[6]) and "reach" in str(e1[8])
    # Demo 2 loses tracking for 2.5 s: two valid pieces, and the dropped stretch with its reason.
    assert [e[2] for e in by["GH010005"]] == [True, False, True]
    lost = by["GH010005"][1]
    assert "tracking lost" in str(lost[3]) and 1.5 < lost[4] < 3.0
    _, n = query(data_root, "SELECT count(*) FROM steps s JOIN episodes e USING (episode_id) WHERE NOT e.valid")
    assert n == [(0,)]  # steps only for valid episodes
    _, feas = query(data_root, "SELECT DISTINCT robot FROM feasibility ORDER BY robot")
    assert feas == [("franka",), ("ur5e",)]
    assert (data_root / "artifacts" / "pictures" / "first_episodes.png").stat().st_size > 10_000


def _check_dataset(data_root: Path) -> None:
    import numpy as np

    from umi_ops.datasets import read_lerobot, read_replay_buffer

    _, eps = query(data_root, "SELECT episode_id, n_steps FROM episodes WHERE valid AND feasible_ur5e "
                              "ORDER BY scene, start_t_ns, episode_id")
    assert eps and all("GH010004" not in str(e[0]) for e in eps)
    _, steps = query(data_root, "SELECT s.tcp_x, s.tcp_y, s.tcp_z, s.gripper_width FROM steps s JOIN episodes e "
                                "USING (episode_id) WHERE e.valid AND e.feasible_ur5e "
                                "ORDER BY e.scene, e.start_t_ns, e.episode_id, s.step_idx")
    out = data_root / "artifacts" / "training_dataset" / "default"
    rb = read_replay_buffer(out / "replay_buffer.zarr")
    assert list(np.asarray(rb["meta"]["episode_ends"])) == list(np.cumsum([e[1] for e in eps]))
    want = np.array(steps, dtype=float)
    assert np.allclose(np.asarray(rb["data"]["robot0_eef_pos"]), want[:, :3], atol=1e-6)
    assert np.allclose(np.asarray(rb["data"]["robot0_gripper_width"])[:, 0], want[:, 3], atol=1e-6)
    assert rb["data"]["camera0_rgb"].shape == (len(want), 224, 224, 3)
    le = read_lerobot(out / "lerobot")
    assert le.info["total_episodes"] == len(eps) and le.info["total_frames"] == len(want)


def test_second_scene_is_incremental_and_reruns_are_identical(data_root: Path) -> None:
    from dagster import DagsterEventType

    from pipelines.run import instance_for, materialize_scene

    instance = instance_for(data_root)
    assert materialize_scene("first", instance).success
    before = _digests(data_root, "first")
    assert before
    shutil.copytree(data_root / "sessions" / "first", data_root / "sessions" / "second")
    run2 = materialize_scene("second", instance)
    assert run2.success
    # Only the new partition was materialized by the second scene run.
    events = instance.get_records_for_run(run2.run_id, of_type=DagsterEventType.ASSET_MATERIALIZATION).records
    parts = {e.event_log_entry.dagster_event.partition for e in events}
    assert parts == {"second"}
    assert _digests(data_root, "first") == before  # untouched
    # Re-materializing an unchanged scene gives identical Parquet content.
    assert materialize_scene("first", instance).success
    assert _digests(data_root, "first") == before
    _, rows = query(data_root, "SELECT scene, count(*) FROM videos GROUP BY scene ORDER BY scene")
    assert rows == [("first", 3), ("second", 3)]
    # Pictures are inline in the metadata (the UI shows no file:// image), their paths relative to the root;
    # checks say their scene.
    from dagster import AssetCheckKey, AssetKey, AssetRecordsFilter

    rec = instance.fetch_materializations(AssetRecordsFilter(asset_key=AssetKey("localized_trajectories"),
                                                             asset_partitions=["second"]), limit=1).records[0]
    meta = rec.asset_materialization.metadata  # type: ignore[union-attr]
    previews = {k: v.value for k, v in meta.items() if k.endswith("_preview")}
    assert previews and all(str(v).startswith("![") and "data:image/png;base64," in str(v) for v in previews.values())
    assert not any("file://" in str(v.value) for v in meta.values())
    paths = [str(v.value) for k, v in meta.items() if k.endswith("_path")]
    assert paths and all(p.startswith("artifacts/pictures/") and (data_root / p).is_file() for p in paths)
    check = instance.event_log_storage.get_latest_asset_check_execution_by_key(
        [AssetCheckKey(AssetKey("filtered_episodes"), "demos_accounted_for")])
    evaluation = next(iter(check.values())).event.dagster_event.event_specific_data  # type: ignore[union-attr]
    assert evaluation.metadata["scene"].value == "first" and evaluation.passed
    # The folder sensor (what `dagster dev` starts) knows what `umi run` did: no run for either scene ...
    from dagster import build_sensor_context

    from pipelines.resources import UmiData
    from pipelines.sensors import scene_folder_sensor
    from umi_ops.scenes import MARKER

    for scene in ("first", "second"):
        (data_root / "sessions" / scene / MARKER).touch()
    ctx = build_sensor_context(instance=instance, resources={"umi": UmiData(root=str(data_root))})
    tick = scene_folder_sensor(ctx)
    assert tick.run_requests == []
    # ... until a scene's files change.
    extra = data_root / "sessions" / "second" / "raw_videos" / "GX010099.MP4"
    shutil.copy(next((data_root / "sessions" / "second" / "raw_videos").glob("*.MP4")), extra)
    ctx = build_sensor_context(instance=instance, cursor=tick.cursor, resources={"umi": UmiData(root=str(data_root))})
    assert [r.partition_key for r in scene_folder_sensor(ctx).run_requests] == ["second"]


def _episode_id(root: Path, scene: str) -> str:
    _, rows = query(root, f"SELECT episode_id FROM episodes WHERE scene = '{scene}' ORDER BY episode_id LIMIT 1")
    return str(rows[0][0])


def test_umi_run_unknown_scene(data_root: Path) -> None:
    r = CliRunner().invoke(app, ["run", "nope"])
    assert r.exit_code != 0 and "does not exist" in r.output


def test_bad_files_are_rows_and_checks_report(data_root: Path) -> None:
    """Through Dagster: bad files become rows with reasons, the run goes on, checks say what is wrong."""
    from pipelines.run import instance_for, materialize_scene

    raw = data_root / "sessions" / "first" / "raw_videos"
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in raw.iterdir()}
    bad = data_root / "sessions" / "bad" / "raw_videos"
    bad.mkdir(parents=True)
    for name in ("GH010002.MP4", "GH010003.MP4"):  # calibration and demo, no mapping video
        shutil.copy(raw / name, bad / name)
    shutil.copy(raw / "GH010003.MP4", bad / "COPY_OF_DEMO.MP4")
    (bad / "EMPTY.MP4").write_bytes(b"")
    (bad / "NOTES.MP4").write_text("not a video")
    run = materialize_scene("bad", instance_for(data_root))
    assert run.success, run.failed_steps
    # No mapping video: the scene check says so, and so do the map and the localization.
    assert set(run.failed_checks) == {"scene_is_usable", "map_reprojection_error", "map_gravity_angle", "frames_kept"}
    _, loc = query(data_root, "SELECT file_name, status, reason FROM localization WHERE scene = 'bad'")
    assert loc == [("GH010003.MP4", "failed", loc[0][2])] and "no usable mapping video" in str(loc[0][2])
    _, rows = query(data_root, "SELECT file_name, status, error FROM videos WHERE scene = 'bad' ORDER BY file_name")
    got = {f: (s, e) for f, s, e in rows}
    # Same bytes under two names: the copy is the duplicate and names the camera's own file, the original.
    assert got["GH010003.MP4"] == ("ok", None)
    assert got["COPY_OF_DEMO.MP4"][0] == "duplicate" and "GH010003.MP4" in got["COPY_OF_DEMO.MP4"][1]
    assert got["EMPTY.MP4"][0] == "error" and "EMPTY.MP4" in got["EMPTY.MP4"][1]
    assert got["NOTES.MP4"][0] == "error" and "NOTES.MP4" in got["NOTES.MP4"][1]
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in raw.iterdir()} == before
    # No map, so no usable frame: the demo is a rejected episode that says so; no dataset can be built.
    _, eps = query(data_root, "SELECT video_ids, valid, reject_kind, reject_reason FROM episodes WHERE scene = 'bad'")
    assert [(e[1], e[2]) for e in eps] == [(False, "no_usable_frames")] and "GH010003" in str(eps[0][0])
    page = CliRunner().invoke(app, ["view", _episode_id(data_root, "bad")])
    assert page.exit_code == 0, page.output  # a rejected episode still has its page: the verdict and reasons
    assert "no_usable_frames" in Path(page.output.split(": ", 1)[1].split(" (")[0]).read_text()
    d = CliRunner().invoke(app, ["dataset", "--scene", "bad"])
    assert d.exit_code == 1 and "no valid episode matches the selection" in d.output
    # umi doctor: every problem of the scene with its reason and a remedy; a clean scene has none.
    doc = CliRunner().invoke(app, ["doctor", "bad"])
    assert doc.exit_code == 1, doc.output
    for want in ("[videos] EMPTY.MP4", "[videos] NOTES.MP4", "[videos] COPY_OF_DEMO.MP4", "delete one copy",
                 "no usable mapping video", "[map] bad", "[episodes] bad:GH010003-0", "what to do:"):
        assert want in doc.output, (want, doc.output)
    assert "[videos] GH010002.MP4" not in doc.output  # the calibration video is fine


def test_umi_run_all_queues_every_complete_scene(data_root: Path) -> None:
    copying = data_root / "sessions" / "copying" / "raw_videos"
    copying.mkdir(parents=True)
    (copying / ".GH010001.MP4.partial").write_bytes(b"half")
    shutil.copytree(data_root / "sessions" / "first", data_root / "sessions" / "second")
    from tests.scale.conftest import reference_run

    reference = reference_run(data_root, ("first", "second"))  # in process, then its outputs removed
    r = CliRunner().invoke(app, ["run", "--all", "--wait"])  # through the queue, a daemon started for it
    assert r.exit_code == 0, r.output
    assert "skip copying: still being copied" in r.output
    assert "first: ok" in r.output and "second: ok" in r.output
    assert "queued 2 scene runs" in r.output and "| success (2/2 scenes done" in r.output
    assert {s: _digests(data_root, s) for s in ("first", "second")} == reference  # the same bytes
    # the queue ran them side by side, each stage with its share of the cores
    from dagster import DagsterRunStatus, RunsFilter

    from pipelines.queue import run_slots, workers_per_run
    from pipelines.run import instance_for

    instance = instance_for(data_root)
    assert "max_concurrent_runs" in (Path(instance.root_directory) / "dagster.yaml").read_text()
    records = instance.get_run_records(RunsFilter(job_name="scene_job", statuses=[DagsterRunStatus.SUCCESS]))
    assert sorted(rec.dagster_run.tags["umi/scene"] for rec in records) == ["first", "second"]
    workers = {rec.dagster_run.run_config["resources"]["umi"]["config"]["workers"] for rec in records}
    assert workers == {workers_per_run(instance)}
    if run_slots(instance) >= 2:
        a, b = sorted(records, key=lambda rec: rec.start_time or 0)
        assert b.start_time is not None and a.end_time is not None and b.start_time < a.end_time


def test_bimanual_demo_whose_pair_is_missing_is_rejected_with_the_file(
        tmp_path: Path, tiny_bimanual, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    from pipelines.run import instance_for, materialize_scene

    root = _root_with(tiny_bimanual, tmp_path, monkeypatch)
    meta = json.loads((root / "sessions" / "first" / "ground_truth" / "session.json").read_text())
    demos = sorted(v["file_name"] for v in meta["videos"] if v["role"] == "demo")
    (root / "sessions" / "first" / "raw_videos" / demos[1]).unlink()  # camera 1's demo is missing
    run = materialize_scene("first", instance_for(root))
    assert run.success, run.failed_steps
    _, eps = query(root, "SELECT video_ids, valid, reject_reason, n_steps FROM episodes")
    assert len(eps) == 1
    vids, valid, reason, n_steps = eps[0]
    assert vids == f"first/{demos[0].rsplit('.', 1)[0]}"
    assert not valid and n_steps == 0 and demos[0] in str(reason)
    assert "no overlapping video from the other camera" in str(reason)


def _check_training(data_root: Path) -> None:
    """trained_checkpoint through Dagster: a few steps on the dataset, a loadable checkpoint, a picture."""
    import torch

    from pipelines.run import instance_for, materialize_asset_job
    from umi_ops.policy.checkpoint import load_policy
    from umi_ops.policy.data import PolicyDataset

    run = materialize_asset_job(instance_for(data_root), "training_job", "trained_checkpoint",
                                {"name": "tiny", "max_steps": 2, "batch_size": 2, "val_fraction": 0.34})
    assert run.success, run.failed_steps
    ckpt = data_root / "checkpoints" / "tiny"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "config.json").exists()
    policy = load_policy(ckpt)
    sample = PolicyDataset(data_root / "artifacts" / "training_dataset" / "default")[0]
    obs = {"images": sample["images"][None], "lowdim": sample["lowdim"][None]}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    b = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert a.shape == (1, 16, 10) and torch.equal(a, b) and torch.isfinite(a).all()
    assert (data_root / "artifacts" / "pictures" / "checkpoint_tiny.png").stat().st_size > 5_000
    _check_evaluation(data_root)


def _check_evaluation(data_root: Path) -> None:
    """policy_evaluation through Dagster: the tiny checkpoint deployed on the simulated UR5e, one episode; the
    results table with one row per episode and a joint-velocity plot (its success is not asserted: two
    optimizer steps teach nothing)."""
    import pyarrow.parquet as pq

    from deploy.evaluation import RESULT_COLUMNS
    from pipelines.run import instance_for, materialize_asset_job

    run = materialize_asset_job(instance_for(data_root), "evaluation_job", "policy_evaluation",
                                {"checkpoint": "tiny", "robots": ["ur5e"], "episodes": 1, "videos": 0})
    assert run.success, run.failed_steps
    out = data_root / "artifacts" / "policy_evaluation" / "tiny"
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 1 and set(RESULT_COLUMNS) <= set(rows[0])
    assert rows[0]["robot"] == "ur5e" and rows[0]["task"] == "cup_arrangement" and rows[0]["policy"].startswith("learned")
    assert rows[0]["latency_matching"] and rows[0]["speed"] == 0.5
    assert (out / "joint_velocity_ur5e.png").stat().st_size > 5_000
    assert (data_root / "calibration" / "latency_ur5e.json").exists()  # measured on the way: there was none
