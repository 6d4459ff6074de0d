"""Asset metadata helpers: row counts, column schemas, markdown summaries."""

from typing import Any

import pyarrow as pa
from dagster import MetadataValue, TableColumn, TableSchema


def table_metadata(name: str, table: pa.Table) -> dict[str, Any]:
    schema = TableSchema(columns=[TableColumn(f.name, str(f.type)) for f in table.schema])
    return {f"{name}/row_count": table.num_rows, f"{name}/schema": MetadataValue.table_schema(schema)}


def markdown_counts(title: str, rows: list[tuple[str, ...]], header: tuple[str, ...]) -> MetadataValue:
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return MetadataValue.md("\n".join(lines))
