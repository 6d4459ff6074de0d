"""The Dagster instance on a real PostgreSQL server (``$UMI_DAGSTER_PG``): a scene run lands there, with the same
Parquet as on the embedded SQLite instance."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures.sessions import artifact_digests
from tests.scale.conftest import reference_run, scene_root


@pytest.mark.e2e
def test_scene_run_on_postgres(tmp_path: Path, tiny_session, postgres_url: str,
                               monkeypatch: pytest.MonkeyPatch) -> None:
    import psycopg2

    from pipelines.run import PG_ENV, instance_for, materialize_scene

    root = scene_root(tmp_path, tiny_session, ("first",))
    reference = reference_run(root, ("first",))
    home = tmp_path / "dagster_home"
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    monkeypatch.setenv(PG_ENV, postgres_url)
    instance = instance_for(root)
    assert "postgres_url:\n      env: UMI_DAGSTER_PG" in (home / "dagster.yaml").read_text()  # no password in it
    run = materialize_scene("first", instance, root=root)
    assert run.success, run.failed_steps
    assert artifact_digests(root, "first") == reference["first"]

    with psycopg2.connect(postgres_url.replace("+psycopg2", "")) as conn, conn.cursor() as cur:
        cur.execute("SELECT run_id, status FROM runs ORDER BY create_timestamp")
        runs = dict(cur.fetchall())
        cur.execute("SELECT DISTINCT asset_key, partition FROM event_logs WHERE dagster_event_type = "
                    "'ASSET_MATERIALIZATION' AND run_id = %s", (run.run_id,))
        materialized = {(key, part) for key, part in cur.fetchall()}
    assert runs[run.run_id] == "SUCCESS" and len(runs) == 2  # the scene run and the catalog run
    assert all(status == "SUCCESS" for status in runs.values())
    assets = {key.strip('[]"') for key, _ in materialized}
    assert {"raw_videos", "tag_detections", "localized_trajectories", "filtered_episodes"} <= assets
    assert {part for _, part in materialized} == {"first"}
    # nothing of the instance's storage went to SQLite files
    assert not list(home.rglob("*.db"))
    # a URL for another driver is refused with the form to use
    monkeypatch.setenv(PG_ENV, postgres_url.replace("+psycopg2", ""))
    with pytest.raises(ValueError, match=r"must be a postgresql\+psycopg2://"):
        instance_for(root)
    monkeypatch.setenv(PG_ENV, postgres_url)
    # a home that keeps SQLite storage is not silently used when a Postgres URL is given
    other = tmp_path / "sqlite_home"
    other.mkdir()
    (other / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    monkeypatch.setenv("DAGSTER_HOME", str(other))
    with pytest.raises(ValueError, match="UMI_DAGSTER_PG is set but this instance keeps its runs in SQLite"):
        instance_for(root)
