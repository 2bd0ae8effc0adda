"""The data parquet files of a LeRobot export: episodes appended as row groups, a new file past a size."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from tactilab.backend.export.lerobot_layout import CHUNKS_SIZE, DATA_PATH, data_schema


class DataFiles:
    """The data parquet files: episodes appended as row groups, a new file past the size limit."""

    def __init__(self, root: Path, features: dict, limit_mb: float):
        self.root, self.schema = root, data_schema(features)
        self.limit_bytes = float(limit_mb) * 1024 * 1024
        self.chunk_index = self.file_index = 0
        self.writer: pq.ParquetWriter | None = None
        self.file_bytes = 0
        self.files: list[str] = []

    def write(self, table: pa.Table) -> tuple[int, int]:
        """Append one episode's table; returns its (chunk_index, file_index)."""
        if self.writer is not None and self.file_bytes + table.nbytes > self.limit_bytes:
            self.close()
            self.file_index += 1
            if self.file_index == CHUNKS_SIZE:
                self.chunk_index, self.file_index = self.chunk_index + 1, 0
        if self.writer is None:
            rel = DATA_PATH.format(chunk_index=self.chunk_index, file_index=self.file_index)
            (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.root / rel, self.schema, compression="snappy")
            self.files.append(rel)
            self.file_bytes = 0
        self.writer.write_table(table, row_group_size=max(1, table.num_rows))
        self.file_bytes += table.nbytes
        return self.chunk_index, self.file_index

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
