"""Smoke test of a real rig behind the configured backend. Runs only with LABD_HARDWARE=1.

It never commands anything but 0 V: it checks that samples arrive in sequence at the configured
rate, that the encoders answer, and that arming, a 0 V command and disarming work. Point it at the
rig's config with LABD_HARDWARE_CONFIG=path/to/rig.toml (default: configs/lab-cart.toml with
backend = "can").
"""

from __future__ import annotations

import os

import pytest

from hw.base import Lifecycle
from hw.registry import open_backend
from labd.config import backend_setup, load_config

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(
        os.environ.get("LABD_HARDWARE") != "1",
        reason="needs a real rig: set LABD_HARDWARE=1 (and LABD_HARDWARE_CONFIG) on the lab PC",
    ),
]


def test_real_rig_streams_samples_in_sequence_and_holds_zero_volts() -> None:
    path = os.environ.get("LABD_HARDWARE_CONFIG")
    cfg = load_config(path, [] if path else ["backend=can"])
    with open_backend(cfg.backend, backend_setup(cfg)) as rig:
        rig.configure(period_s=1.0 / cfg.loop.rate_hz)
        samples = [rig.read() for _ in range(200)]
        seqs = [s.seq for s in samples]
        assert seqs == list(range(seqs[0], seqs[0] + 200)), "samples must arrive in sequence, none lost"
        dt_s = (samples[-1].t_ns - samples[0].t_ns) * 1e-9 / 199
        assert dt_s == pytest.approx(1.0 / cfg.loop.rate_hz, rel=0.05)
        rig.arm()
        for _ in range(50):
            rig.read()
            rig.write(0.0)
        rig.disarm()
        assert rig.state is Lifecycle.DISARMED
