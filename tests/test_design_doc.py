"""docs/DESIGN.md matches the code, both ways: the Dagster definitions, umi_ops.names, every Parquet
schema with its columns and types, the catalog views and the `umi` commands."""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from umi_ops import names, se3

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "DESIGN.md"

#: Each IO-manager table of umi_ops.names.TABLES -> the module and constant of its one pyarrow schema.
SCHEMAS: dict[str, tuple[str, str]] = {
    "raw_videos": ("umi_ops.ingest.registry", "RAW_VIDEOS_SCHEMA"),
    "videos": ("umi_ops.ingest.videos", "VIDEOS_SCHEMA"),
    "frames": ("umi_ops.ingest.videos", "FRAMES_SCHEMA"),
    "imu": ("umi_ops.gopro.reader", "IMU_SCHEMA"),
    "tag_detections": ("umi_ops.markers.detect", "TAG_DETECTIONS_SCHEMA"),
    "gripper_calibrations": ("umi_ops.markers.width", "GRIPPER_CALIBRATIONS_SCHEMA"),
    "widths": ("umi_ops.markers.width", "GRIPPER_WIDTHS_SCHEMA"),
    "camera_calibration": ("umi_ops.slam.stage", "CAMERA_CALIBRATION_SCHEMA"),
    "map_summary": ("umi_ops.slam.stage", "MAP_SUMMARY_SCHEMA"),
    "keyframes": ("umi_ops.slam.stage", "KEYFRAMES_SCHEMA"),
    "trajectories": ("umi_ops.slam.stage", "TRAJECTORIES_SCHEMA"),
    "localization": ("umi_ops.slam.stage", "LOCALIZATION_SCHEMA"),
    "episodes": ("umi_ops.episodes.cut", "EPISODES_SCHEMA"),
    "steps": ("umi_ops.episodes.cut", "STEPS_SCHEMA"),
    "feasibility": ("umi_ops.episodes.stage", "FEASIBILITY_SCHEMA"),
}
#: Schema constants of files that are not IO-manager tables; section 5.4 names their columns.
OTHER_SCHEMAS = {"REPLAY_SCHEMA"}
SHORT_TYPES = {"str": pa.string(), "i32": pa.int32(), "i64": pa.int64(), "f32": pa.float32(), "f64": pa.float64(),
               "bool": pa.bool_()}


# --- reading the document -----------------------------------------------------------------------------
def section(heading: str) -> str:
    """The text under the heading line ``heading`` (e.g. ``### 5.1 Assets``) up to the next heading of
    the same or a higher level."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    level = len(heading) - len(heading.lstrip("#"))
    try:
        start = lines.index(heading)
    except ValueError:
        raise AssertionError(f"{DOC}: no heading {heading!r}") from None
    out: list[str] = []
    for line in lines[start + 1:]:
        m = re.match(r"^(#+) ", line)
        if m and len(m.group(1)) <= level:
            break
        out.append(line)
    return "\n".join(out)


def rows(heading: str) -> list[list[str]]:
    """The cells of every body row of the markdown tables in a section: the rows whose first cell is a
    backticked name (the header and the rule are not)."""
    body = [ln for ln in section(heading).splitlines() if ln.startswith("| `")]
    return [[c.strip() for c in re.split(r"(?<!\\)\|", ln.strip())[1:-1]] for ln in body]


def ticked(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


def first_name(row: list[str]) -> str:
    got = ticked(row[0])
    assert len(got) == 1, f"row {row[0]!r}: the first cell must be one `name`"
    return got[0]


COLUMN = re.compile(r"`([^`]+)` (str|i32|i64|f32|f64|bool)(!?)")


def doc_columns(cell: str, robots: tuple[str, ...]) -> dict[str, tuple[pa.DataType, bool]]:
    """``name -> (type, nullable)`` of a columns cell, ``<p>_*`` and ``<robot>`` expanded."""
    found = COLUMN.findall(cell)
    assert len(found) == len(ticked(cell)), f"a column without a type in: {cell}"
    out: dict[str, tuple[pa.DataType, bool]] = {}
    for name, short, bang in found:
        expanded = se3.pose_column_names(name[:-2]) if name.endswith("_*") else [name]
        if "<robot>" in name:
            expanded = [name.replace("<robot>", r) for r in robots]
        for n in expanded:
            assert n not in out, f"column {n} listed twice"
            out[n] = (SHORT_TYPES[short], not bang)
    return out


# --- the code's side ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def defs() -> Any:
    from pipelines.definitions import defs

    return defs


def schema_of(table: str) -> pa.Schema:
    if table == "episodes":  # EPISODES_SCHEMA plus the per-robot verdict columns
        from umi_ops.episodes.stage import episodes_schema
        from umi_ops.kinematics import ROBOTS

        return episodes_schema(ROBOTS)
    module, attr = SCHEMAS[table]
    schema = getattr(importlib.import_module(module), attr)
    assert isinstance(schema, pa.Schema)
    return schema


def all_tables() -> dict[str, str]:
    """table -> the asset that writes it."""
    out: dict[str, str] = {}
    for asset, tables in names.TABLES.items():
        for t in tables:
            assert t not in out, f"table {t} written by {out[t]} and {asset}"
            out[t] = asset
    return out


# --- the names module against the definitions ---------------------------------------------------------
def test_names_module_matches_the_definitions(defs: Any) -> None:
    graph = defs.resolve_asset_graph()
    keys = {k.to_user_string() for k in graph.get_all_asset_keys()}
    assert keys == set(names.ASSETS) and len(names.ASSETS) == len(set(names.ASSETS))
    partitioned = {k.to_user_string() for k in graph.get_all_asset_keys() if graph.get(k).partitions_def}
    assert partitioned == set(names.SCENE_ASSETS)
    scene_job = defs.resolve_job_def("scene_job")
    assert {k.to_user_string() for k in scene_job.asset_layer.selected_asset_keys} == set(names.SCENE_ASSETS)
    assert set(names.TABLES) == set(names.SCENE_ASSETS)
    catalog = graph.get(next(k for k in graph.get_all_asset_keys() if k.to_user_string() == names.EPISODE_CATALOG))
    assert {k.to_user_string() for k in catalog.parent_keys} == set(names.catalog_assets())
    assert set(SCHEMAS) == set(all_tables()), "every table needs its schema here (and in docs/DESIGN.md 5.2)"
    for v in names.VIEWS:
        assert v.table in names.TABLES[v.asset], v
    assert len({v.name for v in names.VIEWS}) == len(names.VIEWS)


# --- the document against the code, both ways ---------------------------------------------------------
def test_assets_table(defs: Any) -> None:
    graph = defs.resolve_asset_graph()
    by_name = {k.to_user_string(): graph.get(k) for k in graph.get_all_asset_keys()}
    table = rows("### 5.1 Assets")
    assert [first_name(r) for r in table] == list(names.ASSETS)
    tables = all_tables()
    for r in table:
        name, node = first_name(r), by_name[first_name(r)]
        group, parts, upstream, writes = r[1], r[2], r[3], r[4]
        assert group == node.group_name, (name, group)
        assert parts == ("scene" if node.partitions_def else "-"), (name, parts)
        assert set(ticked(upstream)) == {k.to_user_string() for k in node.parent_keys}, (name, upstream)
        listed = {t for t in ticked(writes) if re.fullmatch(r"[a-z0-9_]+", t)}
        assert listed == set(names.TABLES.get(name, ())), (name, writes)
        assert all(tables[t] == name for t in listed)


def test_parquet_tables_and_every_column() -> None:
    from umi_ops.kinematics import ROBOTS

    table = rows("### 5.2 Parquet tables")
    owners = all_tables()
    assert sorted(first_name(r) for r in table) == sorted(owners), "tables in 5.2 vs umi_ops.names.TABLES"
    for r in table:
        name = first_name(r)
        assert ticked(r[1]) == [owners[name]], (name, r[1])
        module, attr = SCHEMAS[name]
        assert attr in ticked(r[2]) and module.replace(".", "/") + ".py" in r[2], (name, r[2])
        want = {f.name: (f.type, f.nullable) for f in schema_of(name)}
        got = doc_columns(r[4], tuple(ROBOTS))
        assert sorted(got) == sorted(want), (
            f"{name}: missing in DESIGN.md {sorted(set(want) - set(got))}, "
            f"not in the code {sorted(set(got) - set(want))}")
        wrong = {c: (got[c], want[c]) for c in want if got[c] != want[c]}
        assert not wrong, f"{name}: (doc, code) type/nullability differ: {wrong}"


def test_every_schema_constant_is_named_in_the_doc() -> None:
    text = DOC.read_text(encoding="utf-8")
    defined = re.compile(r"^([A-Z0-9_]+_SCHEMA)\s*(?::[^=]+)?=\s*pa\.schema\(", re.MULTILINE)
    constants: set[str] = set()
    for path in [*(REPO / "umi_ops").rglob("*.py"), *(REPO / "deploy").rglob("*.py")]:
        constants |= set(defined.findall(path.read_text(encoding="utf-8")))
    assert constants == {a for _, a in SCHEMAS.values()} | OTHER_SCHEMAS
    assert [c for c in sorted(constants) if not re.search(rf"\b{c}\b", text)] == []


def test_files_beside_the_tables_name_their_columns() -> None:
    from deploy.evaluation import RESULT_COLUMNS
    from deploy.replay import REPLAY_SCHEMA

    text = section("### 5.4 Files beside the tables")
    results = text[text.index("**Evaluation results**"):text.index("**Replay results**")]
    replay = text[text.index("**Replay results**"):]
    assert [c for c in ticked(results) if c in RESULT_COLUMNS] == list(RESULT_COLUMNS)
    assert [c for c in ticked(replay) if c in REPLAY_SCHEMA.names] == REPLAY_SCHEMA.names


def test_catalog_views() -> None:
    table = [(first_name(r), *[ticked(c)[0] if ticked(c) else c for c in r[1:]]) for r in rows("### 5.3 Catalog views")]
    assert table == [(v.name, v.asset, v.table, "yes" if v.required else "no") for v in names.VIEWS]


def test_checks_jobs_and_sensors(defs: Any) -> None:
    graph = defs.resolve_asset_graph()
    checks = {k.name: k.asset_key.to_user_string() for k in graph.asset_check_keys}
    assert {first_name(r): ticked(r[1])[0] for r in rows("### Asset checks")} == checks
    jobs = {j.name: {k.to_user_string() for k in j.asset_layer.selected_asset_keys}
            for j in defs.resolve_all_job_defs() if not j.name.startswith("__")}
    assert {first_name(r): set(ticked(r[1])) for r in rows("### Jobs")} == jobs
    assert {first_name(r) for r in rows("### Sensors")} == {s.name for s in defs.sensors or []}


def test_commands() -> None:
    from pipelines.cli import app

    commands = {c.name or (c.callback.__name__.replace("_", "-") if c.callback else "") for c in app.registered_commands}
    assert {first_name(r) for r in rows("## 11. Commands")} == commands


# --- what the views' being required means ---------------------------------------------------------------
def test_a_required_view_without_files_is_an_error_naming_the_asset(tmp_path: Path) -> None:
    from umi_ops.artifacts import write_artifact
    from umi_ops.catalog import MissingViewError, build_catalog

    def write(asset: str) -> None:
        tables = {t: pa.table({"scene": ["a"]}) for t in names.TABLES[asset]}
        write_artifact(tmp_path, asset, "a", tables[asset] if names.TABLES[asset] == (asset,) else tables)

    write(names.VIDEO_TIMESTAMPS)
    assert set(build_catalog(tmp_path).views) == {"videos", "frames", "imu"}  # nothing ingested yet: as it is
    write(names.RAW_VIDEOS)
    with pytest.raises(MissingViewError) as e:
        build_catalog(tmp_path)
    assert ("view steps: no files under artifacts/filtered_episodes/*/steps.parquet; materialize filtered_episodes"
            in str(e.value))
    assert "view videos" not in str(e.value) and "view raw_videos" not in str(e.value)
    for asset in names.SCENE_ASSETS:
        write(asset)
    assert set(build_catalog(tmp_path).views) == {v.name for v in names.VIEWS}
