"""A read-only tap on the active run's tick ring: the dashboard's and Foxglove's view of the ticks.

The tap maps the ring itself (its own mapping, so the run ending and the ring being unlinked never pull
memory from under it) and reads with :meth:`logs.ring.TickRing.since`, which neither consumes nor
writes: the log writer still gets every tick and the loop never waits for a reader.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from labd.core.errors import LogError
from logs.ring import TickRing

#: where the active run's ring is: () -> (run id, ring name) or None (``LoopProcess.active_ring``)
RingSource = Callable[[], "tuple[str, str] | None"]


@dataclass(frozen=True, slots=True)
class TapRead:
    run_id: str
    records: np.ndarray  # the ring's own dtype
    first_of_run: bool  # the first read of this run that holds ticks (a new run started since)


class RunTap:
    """Follows whichever run is active; one instance per reader thread or stream."""

    def __init__(self, source: RingSource) -> None:
        self._source = source
        self._ring: TickRing | None = None
        self._run_id: str | None = None
        self._cursor = 0
        self._fresh = False

    def _follow(self) -> TickRing | None:
        try:
            current = self._source()
        except LogError:
            current = None
        if current is None:
            self._drop()
            return None
        run_id, name = current
        if run_id != self._run_id or self._ring is None:
            self._drop()
            try:
                self._ring = TickRing.attach(name)
            except LogError:  # the run ended between the look and the attach
                return None
            self._run_id, self._cursor, self._fresh = run_id, 0, True
        return self._ring

    def read(self, max_n: int) -> TapRead | None:
        """The ticks since the last read (at most the newest ``max_n``); None while no run is active."""
        ring = self._follow()
        if ring is None or self._run_id is None:
            return None
        records, self._cursor = ring.since(self._cursor, max_n)
        fresh = self._fresh
        if len(records):  # a run is new until its first ticks are read, not its first (empty) look
            self._fresh = False
        return TapRead(self._run_id, records, fresh)

    def latest(self, max_n: int = 1) -> np.ndarray | None:
        """The newest ``max_n`` ticks of the active run (the cursor of :meth:`read` is not moved)."""
        ring = self._follow()
        return None if ring is None else ring.latest(max_n)

    @property
    def dtype(self) -> np.dtype | None:
        return None if self._ring is None else self._ring.dtype

    def _drop(self) -> None:
        if self._ring is not None:
            self._ring.close()
        self._ring, self._run_id = None, None

    def close(self) -> None:
        self._drop()
