"""On-blocks data straight from the simulator, tick by tick, without the loop process.

For benchmarks and quick studies: the same read → write sequence and zero-order hold as the loop, but
no log. Real runs go through :mod:`labd.runkinds.sysid` (the loop, logged to MCAP).
"""

from __future__ import annotations

import numpy as np

from controllers.profile import VoltageProfile
from hw.base import StatusFlags
from sysid.data import FRICTION_KIND, STEP_KIND, OnBlocksData, RunConfig
from sysid.design import FrictionTestDesign, StepTestDesign


def acquire_direct(config: RunConfig, design: StepTestDesign | FrictionTestDesign) -> OnBlocksData:
    """Drive the simulator on blocks with a design's profile: read a sample, then write that tick's volts."""
    from hw.sim_base import open_sim

    rate = config.loop.rate_hz
    period = 1.0 / rate
    profile = VoltageProfile.from_segments(design.segments())
    n = round(profile.duration_s * rate)
    # the fields an on-blocks fit reads (sysid.data.OnBlocksData.from_ticks)
    fields = [("t_ns", "i8"), ("seq", "i8"), ("cart_counts", "i8"), ("status", "i8"), ("volts_applied", "f8")]
    ticks = np.zeros(n, dtype=fields)
    saturated = int(StatusFlags.SATURATED)
    backend = open_sim(config.rig, config.sim, period_s=period)
    with backend:
        backend.configure(period_s=period, on_blocks=True)
        backend.arm()
        for k in range(n):
            sample = backend.read()
            volts = profile.volts_at(k * period)
            backend.write((volts,))
            row = ticks[k]
            row["t_ns"] = sample.t_ns
            row["seq"] = sample.seq
            row["cart_counts"] = sample.counts[0]
            row["status"] = int(sample.status) | (saturated if backend.saturated else 0)
            row["volts_applied"] = volts
    kind = STEP_KIND if isinstance(design, StepTestDesign) else FRICTION_KIND
    return OnBlocksData.from_ticks(ticks, config, run_id="direct", kind=kind, metadata={"backend": "sim"})
