"""Chunked per-step buffers for trajectories: numpy chunks, no per-row Python objects.

Rows are appended a step at a time as arrays (vehicle index, time, position, speed,
acceleration) into preallocated chunks; full chunks are kept and a new one is started, so
memory grows with the recorded rows only and appending never copies what was recorded.
"""

from __future__ import annotations

import numpy as np

_COLUMNS = {
    "vehicle": np.int32,
    "time_s": np.float64,
    "position_m": np.float64,
    "speed_mps": np.float64,
    "accel_mps2": np.float64,
}


class TrajectoryBuffer:
    """Append-only columnar buffer of trajectory samples."""

    def __init__(self, chunk_rows: int = 1 << 18) -> None:
        self._chunk_rows = chunk_rows
        self._full: list[dict[str, np.ndarray]] = []
        self._current = self._new_chunk()
        self._fill = 0

    def _new_chunk(self) -> dict[str, np.ndarray]:
        return {name: np.empty(self._chunk_rows, dtype) for name, dtype in _COLUMNS.items()}

    def __len__(self) -> int:
        return len(self._full) * self._chunk_rows + self._fill

    def append(
        self,
        vehicle: np.ndarray,
        time_s: float,
        position_m: np.ndarray,
        speed_mps: np.ndarray,
        accel_mps2: np.ndarray,
    ) -> None:
        """Append one step's samples (arrays of equal length)."""
        count = len(vehicle)
        start = 0
        while start < count:
            room = self._chunk_rows - self._fill
            take = min(room, count - start)
            end = self._fill + take
            chunk = self._current
            chunk["vehicle"][self._fill : end] = vehicle[start : start + take]
            chunk["time_s"][self._fill : end] = time_s
            chunk["position_m"][self._fill : end] = position_m[start : start + take]
            chunk["speed_mps"][self._fill : end] = speed_mps[start : start + take]
            chunk["accel_mps2"][self._fill : end] = accel_mps2[start : start + take]
            self._fill = end
            start += take
            if self._fill == self._chunk_rows:
                self._full.append(self._current)
                self._current = self._new_chunk()
                self._fill = 0

    def chunks(self) -> list[dict[str, np.ndarray]]:
        """The recorded rows as chunks of columns, in order (views, not copies: the last
        chunk is the filled part of the current one)."""
        last = {k: v[: self._fill] for k, v in self._current.items()}
        return [*self._full, last] if self._fill or not self._full else list(self._full)
