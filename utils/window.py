"""The last N rows of a per-scan float64 record: what a loop detector that runs for days reports its latency
and lag from, in memory that stops growing (N x columns x 8 bytes), where a list of every scan's numbers
would grow by one entry per scan for the detector's life."""
from __future__ import annotations

import threading

import numpy as np


class Window:
    """Rows of `columns` float64 values, the last `capacity` appended kept, oldest first. Appends and reads may
    come from different threads (the detector's learner appends in its worker while lag() reads): a lock
    makes each read a snapshot of the rows appended before it."""

    def __init__(self, columns: tuple[str, ...] | list[str], capacity: int):
        if capacity < 1:
            raise ValueError(f'Window: capacity {capacity} < 1')
        self.columns, self.capacity = tuple(columns), int(capacity)
        self.count = 0  # rows appended since creation, clear or load
        self._lock = threading.Lock()
        # grown by doubling up to capacity: a short session holds a short array, not capacity rows
        self._rows = np.zeros((min(self.capacity, 256), len(self.columns)), dtype=np.float64)

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    def append(self, *values: float) -> None:
        if len(values) != len(self.columns):
            raise ValueError(f'Window.append: {len(values)} values for the columns {self.columns}')
        with self._lock:
            i = self.count % self.capacity
            if i >= len(self._rows):
                grown = np.zeros((min(2 * len(self._rows), self.capacity), len(self.columns)), dtype=np.float64)
                grown[:len(self._rows)] = self._rows
                self._rows = grown
            self._rows[i] = values
            self.count += 1

    def rows(self) -> np.ndarray:
        """(len(self), len(columns)) float64, oldest first (a copy)."""
        with self._lock:
            count, rows = self.count, self._rows
            if count <= self.capacity:
                return rows[:count].copy()
            i = count % self.capacity
            return np.concatenate([rows[i:], rows[:i]])

    def column(self, name: str) -> np.ndarray:
        """(len(self),) float64 of one column, oldest first."""
        return self.rows()[:, self.columns.index(name)]

    def clear(self) -> None:
        """Forget every row: e.g. a benchmark's warm-up."""
        with self._lock:
            self.count = 0

    def state_dict(self) -> dict:
        return {'columns': list(self.columns), 'rows': self.rows()}

    def load_state_dict(self, sd: dict, where: str = 'Window') -> None:
        """Rows saved by a window of the same columns (a smaller capacity keeps the newest of them)."""
        if tuple(sd['columns']) != self.columns:
            raise ValueError(f'{where}: saved columns {list(sd["columns"])}, expected {list(self.columns)}')
        rows = np.asarray(sd['rows'], dtype=np.float64).reshape(-1, len(self.columns))[-self.capacity:]
        # oldest first from index 0: when full, the next append overwrites the oldest (index count % capacity)
        with self._lock:
            self._rows = np.zeros((max(len(rows), min(self.capacity, 256)), len(self.columns)), dtype=np.float64)
            self._rows[:len(rows)] = rows
            self.count = len(rows)
