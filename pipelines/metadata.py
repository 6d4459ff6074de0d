"""Asset metadata helpers: row counts, column schemas, tables, and pictures the Dagster UI shows inline."""

import base64
import io
from pathlib import Path
from typing import Any

import pyarrow as pa
from dagster import MetadataValue, TableColumn, TableRecord, TableSchema

#: Pictures wider than this are scaled down for the inline preview (the file keeps its full size).
PREVIEW_MAX_WIDTH_PX = 1400


def table_metadata(name: str, table: pa.Table) -> dict[str, Any]:
    schema = TableSchema(columns=[TableColumn(f.name, str(f.type)) for f in table.schema])
    return {f"{name}/row_count": table.num_rows, f"{name}/schema": MetadataValue.table_schema(schema)}


def markdown_counts(title: str, rows: list[tuple[str, ...]], header: tuple[str, ...]) -> MetadataValue:
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return MetadataValue.md("\n".join(lines))


def rows_table(rows: list[dict[str, Any]]) -> MetadataValue:
    """Rows (dicts with the same keys) as Dagster table metadata: the UI shows every column, sortable."""
    if not rows:
        return MetadataValue.table([], schema=TableSchema(columns=[]))
    columns = [TableColumn(k, _table_type(v)) for k, v in rows[0].items()]
    records = [TableRecord({k: _table_value(v) for k, v in r.items()}) for r in rows]
    return MetadataValue.table(records, schema=TableSchema(columns=columns))


def _table_type(v: Any) -> str:
    return "bool" if isinstance(v, bool) else "int" if isinstance(v, int) else "float" if isinstance(v, float) \
        else "string"


def _table_value(v: Any) -> str | int | float | bool | None:
    return v if v is None or isinstance(v, (str, int, float, bool)) else str(v)


def relative_path(path: Path, root: Path) -> str:
    """``path`` relative to the data root (so a moved root still names it), else as it is."""
    try:
        return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(path)


def picture(label: str, path: Path, root: Path) -> dict[str, MetadataValue]:
    """Metadata that shows the PNG at ``path`` in the Dagster UI: markdown with the picture inline as a base64
    ``data:`` URI (the UI renders no ``file://`` image), its path relative to the data root below it, and
    ``<label>_path`` for the path alone."""
    rel = relative_path(path, root)
    try:
        data = _preview_png(Path(path))
    except OSError as e:
        return {label: MetadataValue.md(f"*{label}: picture not readable ({e})*"),
                f"{label}_path": MetadataValue.path(rel)}
    uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    return {label: MetadataValue.md(f"![{label}]({uri})\n\n`$UMI_DATA/{rel}`"), f"{label}_path": MetadataValue.path(rel)}


def _preview_png(path: Path) -> bytes:
    from PIL import Image

    with Image.open(path) as im:
        if im.width <= PREVIEW_MAX_WIDTH_PX:
            return path.read_bytes()
        h = round(im.height * PREVIEW_MAX_WIDTH_PX / im.width)
        small = im.convert("RGB").resize((PREVIEW_MAX_WIDTH_PX, h), Image.Resampling.LANCZOS)
        buf = io.BytesIO()
        small.save(buf, format="PNG", optimize=True)
        return buf.getvalue()
