"""Fixtures shared by the workbench tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from rerun.chunk import RrdReader


def _logged_values(path: Path, timeline: str | None = "frame") -> dict[str, list]:
    """Entity path -> per non-static row its component values ({component: [value]}, row ids left out), in order;
    only the rows on `timeline` when one is given. One element per row, not per chunk: how the SDK's batcher groups
    rows into chunks depends on timing (a loaded machine groups two rows that an idle one sends apart)."""
    values: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.is_static or (timeline is not None and timeline not in chunk.timeline_names):
            continue
        batch = chunk.to_record_batch()
        columns = {name: batch.column(name).to_pylist() for name in sorted(batch.schema.names) if ":" in name}
        rows = values.setdefault(chunk.entity_path, [])
        rows += [{name: [column[i]] for name, column in columns.items()} for i in range(batch.num_rows)]
    return values


@pytest.fixture
def logged_values() -> Callable[..., dict[str, list]]:
    """`logged_values(rrd_path, timeline="frame")`: what a recording logged, per entity path."""
    return _logged_values
