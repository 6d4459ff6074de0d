"""Defaults of Dagster ``Config`` fields read from the library's dataclasses, so each default is declared once.

``Field(default_factory=library_default("umi_ops.episodes.cut:EpisodeConfig", "freq_hz"))`` reads the field's
default when a run's config is made, not when the code location loads (the library modules import scipy, MuJoCo
and PyAV; every step process of a run loads the definitions). The Dagster launchpad shows such a field as
optional; its description says whose default it takes.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any


def library_default(where: str, field: str) -> Callable[[], Any]:
    """A ``default_factory`` returning the default of ``field`` of the dataclass ``where`` (``"module:Class"``);
    tuples come back as lists (Dagster config has lists, not tuples)."""

    def factory() -> Any:
        module, _, name = where.partition(":")
        cls = getattr(importlib.import_module(module), name)
        f = {f.name: f for f in dataclasses.fields(cls)}[field]
        value = f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]
        return list(value) if isinstance(value, tuple) else value

    return factory
