"""Fixtures shared by the workbench tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from rerun.chunk import RrdReader


def _logged_values(path: Path, timeline: str | None = "frame") -> dict[str, list]:
    """Entity path -> the component values of its non-static rows (row ids left out), in order; only the rows on
    `timeline` when one is given."""
    values: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.is_static or (timeline is not None and timeline not in chunk.timeline_names):
            continue
        batch = chunk.to_record_batch()
        columns = sorted(name for name in batch.schema.names if ":" in name)
        values.setdefault(chunk.entity_path, []).append({name: batch.column(name).to_pylist() for name in columns})
    return values


@pytest.fixture
def logged_values() -> Callable[..., dict[str, list]]:
    """`logged_values(rrd_path, timeline="frame")`: what a recording logged, per entity path."""
    return _logged_values
