"""Where a study's rows go: Parquet, written as each trial completes, so that a killed study loses at most the
trials in flight, and a rerun skips what is done.

Each completed row is written at once as its own small Parquet file under ``parts/`` (written to a temporary
name and renamed, so a file is whole or absent). :meth:`ResultStore.compact` folds the parts into
``trials.parquet`` (results: identical for the same study on any number of workers) and ``timing.parquet``
(each trial's wall time and worker, which are not), then removes the parts. A crash between the two steps
leaves rows in both places; reading de-duplicates by key.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType
from typing import Any

from ..extras import require

__all__ = ["ResultStore", "TIMING_COLUMNS"]

#: Columns that describe how a trial ran rather than what it found (kept in ``timing.parquet``).
TIMING_COLUMNS: tuple[str, ...] = ("elapsed_s", "worker", "traceback")


def _pa() -> tuple[ModuleType, ModuleType]:
    """``pyarrow`` and ``pyarrow.parquet``, imported where a study reads or writes its rows."""
    pa = require("pyarrow", "study", "a study's rows in Parquet")
    pq = require("pyarrow.parquet", "study", "a study's rows in Parquet")
    return pa, pq


class ResultStore:
    """The rows of one study folder.

    Parameters
    ----------
    folder : str or Path
        The study's output folder.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.parts = self.folder / "parts"
        self.parts.mkdir(parents=True, exist_ok=True)

    @property
    def trials_path(self) -> Path:
        """``trials.parquet``: one row per trial (key, identity, sampled values, metrics, status, error)."""
        return self.folder / "trials.parquet"

    @property
    def timing_path(self) -> Path:
        """``timing.parquet``: per key, wall time and worker."""
        return self.folder / "timing.parquet"

    def add(self, row: dict[str, Any]) -> None:
        """Write one completed row now (whole or not at all).

        Parameters
        ----------
        row : dict
            A row from :func:`~fesmpc.studies.trial.run_trial`.
        """
        pa, pq = _pa()
        table = pa.Table.from_pylist([row])
        tmp = self.parts / f".{row['key']}.{uuid.uuid4().hex}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.parts / f"{row['key']}.parquet")

    def claim(self, identity: str, name: str) -> None:
        """Record which study this folder holds (``study.json``), or refuse one that holds another (a changed
        study file defines other trials: its rows would mix with these).

        Parameters
        ----------
        identity : str
            :meth:`~fesmpc.studies.study.Study.identity`.
        name : str
            The study's name.
        """
        import json

        manifest = self.folder / "study.json"
        if manifest.exists():
            held = json.loads(manifest.read_text())
            if held.get("identity") != identity:
                from ..errors import InputError

                raise InputError(
                    f"{self.folder} holds the rows of study {held.get('name')!r} with other trials "
                    f"(identity {held.get('identity')}; this one {identity}): the study file changed or "
                    "another study uses the folder; choose another --out"
                )
            return
        manifest.write_text(json.dumps({"name": name, "identity": identity}, indent=2))

    def rows(self, keys: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Every row written so far (compacted and parts), one per key; only those of ``keys`` if given.

        Parameters
        ----------
        keys : iterable of str, optional
            Keep only these.
        """
        return list(self._read(keys)[0].values())

    def _read(self, keys: Iterable[str] | None = None) -> tuple[dict[str, dict[str, Any]], list[Path]]:
        _, pq = _pa()
        rows: dict[str, dict[str, Any]] = {}
        for path in [self.trials_path] if self.trials_path.exists() else []:
            timing = {}
            if self.timing_path.exists():
                timing = {r["key"]: r for r in pq.read_table(self.timing_path).to_pylist()}
            for r in pq.read_table(path).to_pylist():
                rows[r["key"]] = {**r, **{k: v for k, v in timing.get(r["key"], {}).items() if k != "key"}}
        parts = sorted(self.parts.glob("*.parquet"))
        for part in parts:
            for r in pq.read_table(part).to_pylist():
                rows[r["key"]] = r
        if keys is not None:
            wanted = set(keys)
            rows = {k: r for k, r in rows.items() if k in wanted}
        return rows, parts

    def done_keys(self) -> set[str]:
        """Keys of the trials with a row."""
        return set(self._read()[0])

    def compact(self, order: Iterable[str] | None = None) -> Path:
        """Fold the parts into ``trials.parquet`` and ``timing.parquet`` (only the rows of ``order``'s keys,
        in that order, where given) and remove them.

        Parameters
        ----------
        order : iterable of str, optional
            Keys in the order the rows should have (the study's trial order).
        """
        pa, pq = _pa()
        order = None if order is None else list(order)
        by_key, read = self._read(order)
        rows = list(by_key.values())
        if order is not None:
            rank = {k: i for i, k in enumerate(order)}
            rows.sort(key=lambda r: rank[r["key"]])
        results = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
        timing = [{"key": r["key"], **{k: r.get(k) for k in TIMING_COLUMNS}} for r in rows]
        for data, path in ((results, self.trials_path), (timing, self.timing_path)):
            tmp = path.with_suffix(f".{uuid.uuid4().hex}.tmp")
            pq.write_table(_typed(pa.Table.from_pylist(_uniform(data))), tmp)
            os.replace(tmp, path)
        for part in read:  # only the parts folded in (another writer's newer ones stay)
            part.unlink()
        return self.trials_path


def _typed(table: Any) -> Any:
    """Columns pyarrow could only type as null (every trial failed, or none kept the metric) as float64, or
    lists of float64: the same schema whatever the trials found.

    Parameters
    ----------
    table : pyarrow.Table
        The rows as pyarrow typed them (pyarrow has no type information: ``Any`` here).

    Returns
    -------
    pyarrow.Table
        The same rows, the null-typed columns cast.
    """
    pa, _ = _pa()
    fields = []
    for f in table.schema:
        if pa.types.is_null(f.type):
            fields.append(pa.field(f.name, pa.float64()))
        elif pa.types.is_list(f.type) and pa.types.is_null(f.type.value_type):
            fields.append(pa.field(f.name, pa.list_(pa.float64())))
        else:
            fields.append(f)
    return table.cast(pa.schema(fields))


def _uniform(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows with the same columns (a failed row lacks nothing, but members of different populations may)."""
    cols: dict[str, None] = {}
    for r in rows:
        cols.update(dict.fromkeys(r))
    return [{c: r.get(c) for c in cols} for r in rows]
