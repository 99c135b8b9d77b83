"""The loop's own process: the handle its owner holds, the process, the run log, and their messages.

- :mod:`labd.loopproc.handle` — :class:`LoopProcess`, the owner's handle (the daemon, ``labd run``);
- :mod:`labd.loopproc.server` — the loop process itself: backend open at 0 V, run / reset / close;
- :mod:`labd.loopproc.messages` — what the two say over their pipe, as typed records;
- :mod:`labd.loopproc.runlog` — each run's ring and log writer, opened before anything moves;
- :mod:`labd.loopproc.status` — :class:`LoopStatus`, a snapshot for ``GET /rig`` and ``labd status``;
- :mod:`labd.loopproc.inprocess` — :func:`run_in_process`, one run without the loop process.
"""

from labd.loopproc.handle import LoopBusyError, LoopProcess, zero_through_fresh_handle
from labd.loopproc.inprocess import run_in_process
from labd.loopproc.runlog import ActiveRun, close_run_log, open_run_log
from labd.loopproc.status import LoopStatus, histogram_quantile

__all__ = [
    "ActiveRun",
    "LoopBusyError",
    "LoopProcess",
    "LoopStatus",
    "close_run_log",
    "histogram_quantile",
    "open_run_log",
    "run_in_process",
    "zero_through_fresh_handle",
]
