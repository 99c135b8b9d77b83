"""The live ticks on the Foxglove WebSocket protocol (``labd serve --foxglove PORT``).

A thread follows the active run's tick ring (:class:`labd.dashboard.tap.RunTap`, read-only) and
publishes every tick on the topic ``/tick`` of a ``foxglove-sdk`` server, protobuf-encoded with the
very FileDescriptorSet the MCAP writer stores for ``/tick`` (docs/logs.md), so Foxglove shows a live run
with the same layouts as its logs (``docs/foxglove-cart-layout.json``). Nothing is encoded while no
client is subscribed. The loop runs in its own process; this thread only reads shared memory.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from labd.dashboard.tap import RingSource, RunTap
from labd.errors import ConfigError, LabError
from logs.tickcodec import TICK_MESSAGE_SIZE, TICK_SCHEMA_DATA, TICK_SCHEMA_NAME, encode_ticks

log = logging.getLogger("labd.foxglove")

TOPIC = "/tick"
#: how often the thread looks at the ring (ticks are published in batches of ~20 ms)
POLL_S = 0.02
#: the most ticks a second sent to Foxglove; faster runs are decimated evenly
MAX_RATE_HZ = 1000.0


def tick_schema() -> tuple[str, str, bytes]:
    """(schema name, encoding, data) of ``/tick``: the same FileDescriptorSet the MCAP log carries."""
    return TICK_SCHEMA_NAME, "protobuf", TICK_SCHEMA_DATA


def tick_messages(records: np.ndarray) -> list[bytes]:
    """One encoded ``/tick`` message per record."""
    wire = encode_ticks(records)
    return [wire[i : i + TICK_MESSAGE_SIZE] for i in range(0, len(wire), TICK_MESSAGE_SIZE)]


class FoxgloveBridge:
    """A Foxglove WebSocket server publishing the active run's ticks; :meth:`close` stops both."""

    def __init__(self, source: RingSource, *, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._tap = RunTap(source)
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="labd", host=host, port=port, context=self._context)
        except Exception as err:  # the SDK raises its own error type for a port in use
            raise ConfigError(f"--foxglove: cannot listen on {host}:{port}: {err}") from err
        name, encoding, data = tick_schema()
        self._channel = foxglove.Channel(
            TOPIC,
            schema=foxglove.Schema(name=name, encoding=encoding, data=data),
            message_encoding="protobuf",
            context=self._context,
        )
        self._stop = threading.Event()
        self._offset_ns = 0  # wall clock minus the run's t_ns, fixed at the run's first batch
        self.published = 0
        self._thread = threading.Thread(target=self._run, name="labd-foxglove", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        port: int = self._server.port
        return port

    def _run(self) -> None:
        while not self._stop.wait(POLL_S):
            try:
                self.publish_once()
            except Exception:  # the stream must never take the daemon down
                log.exception("foxglove: publishing failed (continuing)")

    def publish_once(self) -> int:
        """Publish what the ring holds since the last call; returns how many ticks were sent."""
        read = self._tap.read(max_n=int(MAX_RATE_HZ * 2))
        if read is None or len(read.records) == 0:
            return 0
        records = read.records
        if read.first_of_run or not self._offset_ns:
            self._offset_ns = time.time_ns() - int(records["t_ns"][-1])
        if not self._channel.has_sinks():
            return 0
        records = records[:: _decimation(records)]
        log_times = (records["t_ns"].astype(np.int64) + self._offset_ns).tolist()
        for message, log_time in zip(tick_messages(records), log_times, strict=True):
            self._channel.log(message, log_time=log_time)
        self.published += len(records)
        return len(records)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._tap.close()
        self._channel.close()
        self._server.stop()


def _decimation(records: np.ndarray) -> int:
    """Every k-th tick so that at most MAX_RATE_HZ go out (k from the batch's own tick spacing)."""
    if len(records) < 2:
        return 1
    span_ns = float(records["t_ns"][-1] - records["t_ns"][0])
    if span_ns <= 0:
        return 1
    rate_hz = (len(records) - 1) * 1e9 / span_ns
    return max(1, math.ceil(rate_hz / MAX_RATE_HZ - 1e-9))


def start_bridge(daemon_getter: Any, *, host: str, port: int) -> FoxgloveBridge:
    """A bridge following ``daemon_getter()``'s rig (the daemon exists once the app's lifespan ran)."""

    def source() -> tuple[str, str] | None:
        daemon = daemon_getter()
        if daemon is None:
            return None
        try:
            ring: tuple[str, str] | None = daemon.rig.active_ring()
        except LabError:  # the rig is not open (the daemon is starting or stopping)
            return None
        return ring

    return FoxgloveBridge(source, host=host, port=port)
