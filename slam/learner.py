"""Online learning beside the loop detector: the configured method (methods/, OCLPlace by default) learns from
the same stream of scans, after each query has been answered, so learning never delays a query.

Modes (loop_closure.learning, besides frozen): `sync` learns right after each answer inside
`LoopDetector.add` (reproducible: tests, comparisons); `background` hands frames to a worker thread through a
queue of at most loop_closure.max_lag_frames frames and skips (counts) frames that arrive while it is full, so
a slow learner falls behind instead of slowing the stream. Frames reach the method in stream batches of
ocl.stream_batch consecutive frames of one session (the method's environment id), with the detector's running
scan count as frame id (`Method.frames_seen` numbers the frames); `flush` learns the last, partial batch of a
session (LoopDetector.new_session, close), so no frame waits in it for the next session or is lost.

No ground truth: frames carry odometry positions, so pair formation and mining see only odometry. A verified
closure (slam/icp.py) becomes a loop pair: the query and the matched database frame, placed where the
registration puts it relative to the query, enter the STM as a pair, and `VerifiedLoops` is the method's
loop gate (memory.mining.LoopGate, asked by memory.batches.mine_triplets): frames far apart in time are
positives of each other only when a verified closure joined them, so odometry drift cannot teach a wrong loop
positive.
"""
from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from datasets.stream import Frame
from memory.items import Items
from utils.window import Window

_FLUSH = object()  # a queue entry: the worker learns its pending partial batch (OnlineLearner.flush)


def _keys(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Order-free int64 key of frame-id pairs (ids < 2**31)."""
    return (np.minimum(a, b) << 31) | np.maximum(a, b)


class VerifiedLoops:
    """Frame-id pairs joined by a verified closure; call(anchor ids (B,), pool ids (n,)) -> (B, n) bool."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, dtype=np.int64)

    def add(self, a: int, b: int) -> None:
        self.keys = np.union1d(self.keys, _keys(np.int64(a), np.int64(b)))

    def __call__(self, anchors: np.ndarray, pool: np.ndarray) -> np.ndarray:
        a, b = np.asarray(anchors, dtype=np.int64), np.asarray(pool, dtype=np.int64)
        return np.isin(_keys(a[:, None], b[None, :]), self.keys)

    def __len__(self) -> int:
        return len(self.keys)


class OnlineLearner:
    """Feeds frames and verified loop pairs to `method`; calls publish() every `publish_every` optimiser steps
    (the detector then copies the weights to its query network and re-embeds its database)."""

    def __init__(self, method, mode: str, stream_batch: int, publish_every: int, max_lag_frames: int,
                 publish: Callable[[], None], window: int):
        self.method, self.mode, self.stream_batch = method, mode, stream_batch
        self.publish_every, self.publish = publish_every, publish
        self.loops = VerifiedLoops()
        method.loop_gate = self.loops
        self.pending: list[Frame] = []  # the stream batch being gathered (consecutive frame indices)
        self.learned = self.skipped = self.loop_pairs = self.publishes = 0
        # the last `window` frames (utils.window): wall seconds of learning per frame learned (batch time / batch
        # size), and per submitted frame (background mode) the frames queued and the age of the oldest, s
        self.learn_s = Window(('seconds',), window)
        self.lag = Window(('frames', 'seconds'), window)
        self._queue: queue.Queue = queue.Queue(maxsize=max_lag_frames)
        self._error: BaseException | None = None
        self._worker = None
        self.start()

    def start(self) -> None:
        """Start the background worker (background mode; at construction, and again after close)."""
        if self.mode == 'background' and self._worker is None:
            self._worker = threading.Thread(target=self._run, name='oclplace-learner', daemon=True)
            self._worker.start()

    # ---- the stream side ----
    def submit(self, frame: Frame, loop_pairs: list[tuple[Frame, Frame]]) -> None:
        """One answered frame and its verified closures as (query, match placed by the registration)."""
        self._raise()
        if self._worker is None:
            self._learn(frame, loop_pairs)
            return
        now = time.perf_counter()
        with self._queue.mutex:  # the worker pops under this lock
            pending = list(self._queue.queue)
        self.lag.append(len(pending), now - pending[0][2] if pending else 0.0)
        try:
            self._queue.put_nowait((frame, loop_pairs, time.perf_counter()))
        except queue.Full:
            self.skipped += 1

    def drain(self) -> None:
        """Wait until every queued frame has been learned (before save, at the end of a stream)."""
        if self._worker is not None:
            self._queue.join()
        self._raise()

    def flush(self) -> None:
        """Learn the pending partial stream batch now (a session's end, close) and wait for it. In background
        mode the worker does it, after the frames queued before: it alone touches `pending` and the method."""
        if self._worker is None:
            self._flush()
        else:
            self._queue.put(_FLUSH)  # waits for a free slot when the queue is full: a boundary may wait
            self._queue.join()
        self._raise()

    def close(self) -> None:
        """Learn the pending frames, then stop the worker (which does both, after the frames queued before)."""
        if self._worker is None:
            self._flush()
        else:
            self._queue.put(_FLUSH)
            self._queue.put(None)
            self._worker.join()
            self._worker = None
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            raise RuntimeError(f'online learning failed: {self._error!r}') from self._error

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                if self._error is None and item is _FLUSH:
                    self._flush()
                elif self._error is None:
                    self._learn(*item[:2])
            except BaseException as e:  # reported to the stream at its next submit/drain
                self._error = e
            finally:
                self._queue.task_done()
        self._queue.task_done()

    # ---- learning ----
    def _learn(self, frame: Frame, loop_pairs: list[tuple[Frame, Frame]]) -> None:
        t0 = time.perf_counter()
        if self.pending and (frame.index != self.pending[-1].index + 1 or frame.env != self.pending[-1].env):
            # a skipped frame or a new session ends the batch
            self._observe()
        self.pending.append(frame)
        if len(self.pending) == self.stream_batch:
            self._observe()
        for query, match in loop_pairs:
            self._add_loop_pair(query, match)
        self.learn_s.append(time.perf_counter() - t0)
        self.learned += 1

    def _flush(self) -> None:
        if self.pending:
            self._observe()

    def _observe(self) -> None:
        m = self.method
        m.frames_seen = self.pending[0].index  # frame ids = detector indices (verified loops name them)
        steps = m.steps
        m.observe(self.pending)
        self.pending = []
        if m.steps // self.publish_every > steps // self.publish_every:
            self.publish()
            self.publishes += 1

    def _add_loop_pair(self, query: Frame, match: Frame) -> None:
        m = self.method
        if not m.trains:
            return
        images = np.stack([query.image, match.image])
        pair = Items.of_frames([query, match], m.embed(images), 0)
        pair.frame_id = np.array([query.index, match.index], dtype=np.int64)
        pair.partner = np.array([1, 0], dtype=np.int64)
        m.recent.append(pair)
        m.stm.add_pair(pair)
        self.loops.add(query.index, match.index)
        self.loop_pairs += 1

    # ---- state ----
    def state_dict(self) -> dict:
        return {'pending': [{'index': f.index, 'image': f.image, 'position': f.position, 'time': f.time,
                             'env': f.env} for f in self.pending],
                'loops': self.loops.keys, 'counts': [self.learned, self.skipped, self.loop_pairs, self.publishes],
                'lag': self.lag.rows(), 'learn_s': self.learn_s.column('seconds')}

    def load_state_dict(self, sd: dict) -> None:
        self.pending = [Frame(index=int(f['index']), image=np.asarray(f['image'], dtype=np.uint8),
                              position=np.asarray(f['position'], dtype=np.float64), time=float(f['time']),
                              env=int(f['env'])) for f in sd['pending']]
        self.loops.keys = np.asarray(sd['loops'], dtype=np.int64)
        self.learned, self.skipped, self.loop_pairs, self.publishes = (int(v) for v in sd['counts'])
        # files saved before the lag was kept have none: lag() then covers the frames since the load
        self.lag.load_state_dict({'columns': self.lag.columns, 'rows': sd.get('lag', np.zeros((0, 2)))})
        self.learn_s.load_state_dict({'columns': ('seconds',), 'rows': sd.get('learn_s', [])})
