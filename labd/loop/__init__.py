"""The fixed-rate loop: the only caller of the backend and the controllers during a run.

``runloop`` — one run, from the checks before arming to the outcome, and its ticks (:func:`execute_run`);
``pacing`` — the run's pacing mode and how the process is tuned for it; ``pacers`` — one pacer per mode
(how a tick is waited for and how late it was); ``requests``, ``stopramp``, ``housekeeping``, ``stats``
and ``tickrow`` — the state the tick keeps beside its stages; ``control`` — the words shared with the
loop's owner; ``signals`` — SIGTERM/SIGINT/SIGUSR1 in the loop's process. docs/architecture.md follows
one tick through the code.
"""

from labd.loop.control import LATENESS_BUCKETS_NS, RUN_STATES, Ctl, LoopControl, live_fields
from labd.loop.pacing import Pacing, ProcessTuning, choose_pacing, tune_process, untune_process
from labd.loop.runloop import LoopOutcome, RunRefused, execute_run, measure_work_ns
from labd.loop.signals import LoopSignals

__all__ = [
    "LATENESS_BUCKETS_NS",
    "RUN_STATES",
    "Ctl",
    "LoopControl",
    "LoopOutcome",
    "LoopSignals",
    "Pacing",
    "ProcessTuning",
    "RunRefused",
    "choose_pacing",
    "execute_run",
    "live_fields",
    "measure_work_ns",
    "tune_process",
    "untune_process",
]
