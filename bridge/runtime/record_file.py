"""The records file of a site run: an Arrow IPC stream written chunk by chunk.

Why Arrow IPC: pyarrow is already installed (rerun depends on it), the stream
format is appended one record batch at a time with a flush after each, so a
killed daemon leaves a file readable up to its last whole batch (about the last
0.5-0.7 s are lost: one chunk plus the monitor's batch period), the columns
keep their names and types, and the buffers are compressed (zstd) so an hour
at 1 kHz stays a few hundred MB. The run's metadata (role, session, period,
ports, the records format) is in the schema's metadata, written first.
:func:`hapbridge.analysis.records.load_records` reads it back.

Memory stays bounded: nothing is kept after a batch is written.

A write that fails (disk full, the folder gone) raises ``OSError`` to the
caller, which stops recording and says so; the file then holds every batch
written before the failure.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

RECORDS_FORMAT = 3
"""Records of today's daemon: ``records.arrow`` (1 and 2 were the ``records.npz`` of earlier ones)."""


class RecordWriter:
    """Append record chunks (rows x columns) to an Arrow IPC stream file.

    Parameters
    ----------
    path : Path
    columns : sequence of str
    meta : mapping
        JSON-able run metadata stored in the schema (``records_format`` is added).
    compression : str or None
        Buffer compression of the IPC stream (``"zstd"``; None for none).
    """

    def __init__(self, path: Path, columns: Sequence[str], meta: Mapping[str, Any], *,
                 compression: str | None = "zstd") -> None:
        import pyarrow as pa

        self.path = Path(path)
        self.columns = list(columns)
        self._pa = pa
        meta = {**meta, "records_format": RECORDS_FORMAT}
        self.schema = pa.schema([pa.field(c, pa.float64()) for c in self.columns],
                                metadata={"hapbridge": json.dumps(meta)})
        self._file = pa.OSFile(str(self.path), "wb")
        options = pa.ipc.IpcWriteOptions(compression=compression)
        try:
            self._writer = pa.ipc.new_stream(self._file, self.schema, options=options)
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self.rows = 0
        self.closed = False

    def write(self, chunk: np.ndarray) -> None:
        """Append one chunk and flush it to the file; raises OSError when the write fails."""
        pa = self._pa
        try:
            batch = pa.RecordBatch.from_arrays([pa.array(chunk[:, k]) for k in range(chunk.shape[1])],
                                               schema=self.schema)
            self._writer.write_batch(batch)
            self._file.flush()
        except pa.ArrowException as exc:  # pyarrow wraps the OS error (ENOSPC ...)
            raise OSError(str(exc)) from exc
        self.rows += chunk.shape[0]

    def close(self) -> None:
        """End the stream; safe to call twice and after a failed write."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.close()
        except (OSError, self._pa.ArrowException):
            pass
        try:
            self._file.close()
        except (OSError, self._pa.ArrowException):
            pass
