"""The ego's inbox: one bounded queue per sender lane, served round-robin.

Zenoh delivers samples on its own threads; the callback only decides the lane (a configured agent's name,
"own" for this ego's outputs, "other" for anything else worth a look) and appends. The main thread takes
one item from each non-empty lane in turn, so a sender that floods its lane delays the others by at most
one item per round and can push out only its own backlog (a full lane drops its oldest item, counted).
Lanes the caller names as demoted are served only when every other lane is empty: a lane full of junk then
costs the good lanes nothing, and still gets whatever time is left; lanes it names as skipped wait.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from typing import Generic, TypeVar

T = TypeVar("T")


class FairInbox(Generic[T]):
    """Per-lane bounded FIFO queues with round-robin service; thread-safe puts and gets.

    lanes: the lane names known up front (a put on another lane name is dropped and counted).
    capacity: items a lane holds before it drops its oldest; capacity_bytes: the same in payload bytes
      (the `size` given with each put), so a lane of large items cannot take the memory of many.
    """

    def __init__(self, lanes: list[str], capacity: int, capacity_bytes: int = 1 << 62) -> None:
        if capacity < 1 or capacity_bytes < 1:
            raise ValueError(f"capacity: expected >= 1 items and bytes, got {capacity}, {capacity_bytes}")
        self.capacity = capacity
        self.capacity_bytes = capacity_bytes
        self._queues: dict[str, deque[tuple[T, int]]] = {lane: deque() for lane in lanes}
        self._bytes: dict[str, int] = dict.fromkeys(self._queues, 0)
        self._order = list(self._queues)
        self._next = 0
        self._size = 0
        self._cond = threading.Condition(threading.Lock())
        self.dropped: Counter[str] = Counter()  # lane -> items pushed out by a full lane

    def put(self, lane: str, item: T, size: int = 0) -> bool:
        """Append `item` (of `size` bytes) to `lane`; False if that pushed out older items of the lane (or
        the lane is unknown, or the item alone is larger than a lane)."""
        with self._cond:
            q = self._queues.get(lane)
            if q is None or size > self.capacity_bytes:
                self.dropped[lane] += 1
                return False
            pushed_out = False
            while q and (len(q) >= self.capacity or self._bytes[lane] + size > self.capacity_bytes):
                _, old = q.popleft()
                self._bytes[lane] -= old
                self._size -= 1
                self.dropped[lane] += 1
                pushed_out = True
            q.append((item, size))
            self._bytes[lane] += size
            self._size += 1
            self._cond.notify()
            return not pushed_out

    def get(self, timeout: float, demoted: frozenset[str] | set[str] = frozenset(),
            skip: frozenset[str] | set[str] = frozenset()) -> tuple[str, T] | None:
        """(lane, item) from the next non-empty lane after the last one served, lanes in `demoted` only when
        all others are empty, lanes in `skip` not at all (their items stay); None after `timeout` s."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._servable(skip), timeout):
                return None
            n = len(self._order)
            for last_resort in (False, True):
                for i in range(n):
                    lane = self._order[(self._next + i) % n]
                    q = self._queues[lane]
                    if q and (lane in demoted) == last_resort and lane not in skip:
                        self._next = (self._next + i + 1) % n
                        self._size -= 1
                        item, size = q.popleft()
                        self._bytes[lane] -= size
                        return lane, item
            return None  # unreachable: _servable means some lane not skipped holds an item

    def _servable(self, skip: frozenset[str] | set[str]) -> bool:
        """Some lane outside `skip` holds an item (call with the lock held)."""
        return self._size > 0 and (not skip or any(q for lane, q in self._queues.items() if lane not in skip))

    def clear(self, lane: str) -> int:
        """Drop every item waiting in `lane`; returns how many (they are not counted in `dropped`)."""
        with self._cond:
            q = self._queues.get(lane)
            if not q:
                return 0
            n = len(q)
            q.clear()
            self._bytes[lane] = 0
            self._size -= n
            return n

    def __len__(self) -> int:
        with self._cond:
            return self._size

    def heads(self) -> list[T]:
        """The oldest waiting item of every non-empty lane (left in place)."""
        with self._cond:
            return [q[0][0] for q in self._queues.values() if q]

    def backlog(self) -> dict[str, int]:
        """Items waiting per lane."""
        with self._cond:
            return {lane: len(q) for lane, q in self._queues.items()}
