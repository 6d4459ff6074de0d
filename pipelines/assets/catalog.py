"""``episode_catalog``: the DuckDB file with views over every scene's Parquet artifacts."""

from dagster import AssetExecutionContext, AssetKey, Failure, MaterializeResult, MetadataValue, asset

from pipelines.metadata import relative_path
from pipelines.resources import UmiData
from umi_ops.catalog import MissingViewError, build_catalog
from umi_ops.names import EPISODE_CATALOG, catalog_assets


# Upstream: every asset a view reads (umi_ops.names.VIEWS), so the lineage Dagster shows is the catalog's.
@asset(name=EPISODE_CATALOG, group_name="catalog", deps=[AssetKey(a) for a in catalog_assets()])
def episode_catalog(context: AssetExecutionContext, umi: UmiData) -> MaterializeResult:
    """Rebuild ``$UMI_DATA/catalog.duckdb`` (views only; one writer at a time under a file lock)."""
    try:
        info = build_catalog(umi.path)
    except MissingViewError as e:
        raise Failure(description=f"catalog {umi.path / 'catalog.duckdb'} not rebuilt:\n{e}") from None
    context.log.info(f"catalog {info.path}: " + ", ".join(f"{v} {n} rows" for v, n in info.views.items()))
    return MaterializeResult(metadata={
        "path": MetadataValue.path(relative_path(info.path, umi.path)),
        **{f"{v}/row_count": n for v, n in info.views.items()},
    })
