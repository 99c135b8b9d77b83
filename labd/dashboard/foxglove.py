"""The live ticks on the Foxglove WebSocket protocol (``labd serve --foxglove PORT``).

A thread follows the active run's tick ring (:class:`labd.dashboard.tap.RunTap`, read-only) and
publishes every tick on the topic ``/tick`` of a ``foxglove-websocket`` server (protocol
``foxglove.websocket.v1``), protobuf-encoded with the very FileDescriptorSet the MCAP writer stores for
``/tick`` (docs/logs.md), so Foxglove shows a live run with the same layouts as its logs
(``docs/foxglove-cart-layout.json``). A run whose law writes another record layout than the one
advertised (the LQR's gain terms instead of the DLA's K_D and s) has ``/tick`` advertised anew with its
own schema before its first tick is sent. Nothing is encoded while no client is subscribed. The loop
runs in its own process; this thread only reads shared memory.

The stream needs the same key as the REST API, judged by the same function
(:meth:`labd.api.auth.KeyCheck.user_for_key`): a client names it in the URL (``ws://HOST:PORT/?token=KEY``,
what Foxglove's "open connection" takes) or as a WebSocket subprotocol ``labd.token.KEY`` beside
``foxglove.websocket.v1``. Without it the handshake is answered 401 before anything is advertised.
A bad client message is logged in one line naming its size and the error, never its content.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from http import HTTPStatus
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from labd.core.errors import ConfigError, LabError
from labd.dashboard.tap import RingSource, RunTap
from logs.record import TickSchema
from logs.tickcodec import TICK_SCHEMA_NAME, Fields, encode_ticks, fields_of, message_size, schema_data

log = logging.getLogger("labd.foxglove")

TOPIC = "/tick"
#: how often the thread looks at the ring (ticks are published in batches of ~20 ms)
POLL_S = 0.02
#: the most ticks a second sent to Foxglove; faster runs are decimated evenly
MAX_RATE_HZ = 1000.0
#: a WebSocket subprotocol ``labd.token.KEY`` carries the key (browsers cannot set headers on a socket)
TOKEN_SUBPROTOCOL = "labd.token."

#: an HTTP answer instead of the handshake: status, headers, body
_Refusal = tuple[HTTPStatus, list[tuple[str, str]], bytes]
#: judges a key: the principal it belongs to, or None (``labd.api.auth.KeyCheck.user_for_key``)
Authenticate = Callable[[str | None], Any]


def offered_key(path: str, protocols: list[str]) -> str | None:
    """The key a handshake offers: ``?token=KEY`` in its path, else a ``labd.token.KEY`` subprotocol."""
    query = parse_qs(urlsplit(path).query)
    if query.get("token"):
        return query["token"][0]
    for header in protocols:
        for proto in header.split(","):
            proto = proto.strip()
            if proto.startswith(TOKEN_SUBPROTOCOL):
                return proto[len(TOKEN_SUBPROTOCOL) :]
    return None


def channel_info(fields: Fields) -> dict[str, str]:
    """The ``/tick`` channel of a record layout: the same FileDescriptorSet the run's MCAP log carries."""
    return {
        "topic": TOPIC,
        "encoding": "protobuf",
        "schemaName": TICK_SCHEMA_NAME,
        "schema": base64.b64encode(schema_data(fields)).decode("ascii"),
        "schemaEncoding": "protobuf",
    }


def tick_messages(records: np.ndarray) -> list[bytes]:
    """One encoded ``/tick`` message per record."""
    wire = encode_ticks(records)
    size = message_size(fields_of(records))
    return [wire[i : i + size] for i in range(0, len(wire), size)]


class FoxgloveBridge:
    """A Foxglove WebSocket server publishing the active run's ticks; :meth:`close` stops both.

    The server (``foxglove-websocket``, asyncio) runs on an event loop of its own in this bridge's
    thread, so neither the API's event loop nor the loop process ever waits for a viewer.
    """

    def __init__(
        self,
        source: RingSource,
        schema: TickSchema,
        *,
        authenticate: Authenticate,
        host: str = "127.0.0.1",
        port: int = 8765,
    ) -> None:
        self._schema = schema
        self._authenticate = authenticate
        self._tap = RunTap(source)
        self._host = host
        self._port = _check_port(host, port)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._offset_ns = 0  # wall clock minus the run's t_ns, fixed at the run's first batch
        self._subscribers: dict[int, int] = {}  # per channel: a channel a layout replaced has none
        self._channel_id = -1
        self._fields = schema.fields  # the layout of the ticks collected last
        self.published = 0
        self._thread = threading.Thread(target=self._thread_main, name="labd-foxglove", daemon=True)
        self._thread.start()
        if not self._ready.wait(15.0) or self._error is not None:
            self.close()
            raise ConfigError(f"--foxglove: cannot serve on {host}:{port}: {self._error or 'timed out'}")

    @property
    def port(self) -> int:
        return self._port

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as err:  # reported by __init__ (start-up) or logged (later)
            self._error = err
            if self._ready.is_set():
                log.exception("foxglove: the stream stopped")
        finally:
            self._ready.set()

    async def _serve(self) -> None:
        from foxglove_websocket.server import FoxgloveServer, FoxgloveServerListener

        bridge = self

        class _Subscriptions(FoxgloveServerListener):
            def on_subscribe(self, server: Any, channel_id: int) -> None:
                bridge._subscribers[channel_id] = bridge._subscribers.get(channel_id, 0) + 1

            def on_unsubscribe(self, server: Any, channel_id: int) -> None:
                bridge._subscribers[channel_id] = max(0, bridge._subscribers.get(channel_id, 0) - 1)

        async def check_key(path: str, headers: Any) -> _Refusal | None:
            # before the handshake completes: a client without the key never sees a channel
            key = offered_key(path, headers.get_all("Sec-WebSocket-Protocol"))
            if bridge._authenticate(key) is not None:
                return None
            body = b"a key is required: ws://HOST:PORT/?token=KEY or the subprotocol labd.token.KEY\n"
            return HTTPStatus.UNAUTHORIZED, [("Content-Type", "text/plain")], body

        async with FoxgloveServer(
            self._host,
            self._port,
            "labd",
            supported_encodings=["protobuf"],
            logger=_quiet_logger(),
            server_kwargs={"compression": None, "process_request": check_key},
        ) as server:
            server.set_listener(_Subscriptions())
            await server.wait_opened()
            advertised = self._fields
            self._channel_id = await server.add_channel(channel_info(advertised))
            self._ready.set()
            while not self._stop.is_set():
                await asyncio.sleep(POLL_S)
                try:
                    batch = self.collect()
                except Exception:  # the stream must never take the daemon down
                    log.exception("foxglove: reading the ring failed (continuing)")
                    continue
                if self._fields != advertised:
                    # a run whose law writes another record layout (docs/logs.md): /tick is advertised
                    # anew with the run's own schema, as its log carries it; viewers subscribe again
                    await server.remove_channel(self._channel_id)
                    self._subscribers.pop(self._channel_id, None)
                    advertised = self._fields
                    self._channel_id = await server.add_channel(channel_info(advertised))
                    continue  # this batch was encoded for nobody: the new channel has no subscriber yet
                for message, log_time in batch:
                    await server.send_message(self._channel_id, log_time, message)
                self.published += len(batch)

    def collect(self) -> list[tuple[bytes, int]]:
        """The ticks the ring holds since the last call, encoded, with their log times (ns)."""
        read = self._tap.read(max_n=int(MAX_RATE_HZ * 2))
        if read is None or len(read.records) == 0:
            return []
        records = read.records
        if read.first_of_run or not self._offset_ns:
            self._offset_ns = time.time_ns() - int(records["t_ns"][-1])
            self._fields = fields_of(records)  # the run's own layout (its law's record)
        if not self._subscribers.get(self._channel_id):
            return []  # nothing is encoded while nobody listens
        records = records[:: _decimation(records)]
        log_times = (records["t_ns"].astype(np.int64) + self._offset_ns).tolist()
        return list(zip(tick_messages(records), log_times, strict=True))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._tap.close()


def _check_port(host: str, port: int) -> int:
    """The port, once it is known to be free (so a clash is a one-line error, not a dead thread)."""
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            bound: int = s.getsockname()[1]
    except OSError as err:
        raise ConfigError(f"--foxglove: cannot listen on {host}:{port}: {err.strerror or err}") from err
    return bound


class _OneLine(logging.Filter):
    """The package logs a bad client message with its traceback and the raw message (hundreds of kB
    for one deeply nested message); here it is one line with the message's size and the error's type."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[0] is not None:
            what = str(record.msg).split("%", 1)[0].strip().lower() or "error"
            raw = record.args[0] if isinstance(record.args, tuple) and record.args else None
            size = f"{len(raw)} bytes, " if isinstance(raw, str | bytes | bytearray | memoryview) else ""
            record.msg = "foxglove: %s (%s%s; its content is not logged)"
            record.args = (what, size, record.exc_info[0].__name__)
            record.exc_info, record.exc_text = None, None
        else:  # the package's own lines may quote what a client sent (a channel id): one short line
            text = record.getMessage().replace("\n", " ")
            record.msg, record.args = "foxglove: %s", (text[:120],)
        return True


_ONE_LINE = _OneLine()


def _quiet_logger() -> logging.Logger:
    out = logging.getLogger("labd.foxglove.server")
    out.setLevel(logging.WARNING)  # the package logs every connection at INFO
    if _ONE_LINE not in out.filters:
        out.addFilter(_ONE_LINE)
    return out


def _decimation(records: np.ndarray) -> int:
    """Every k-th tick so that at most MAX_RATE_HZ go out (k from the batch's own tick spacing)."""
    if len(records) < 2:
        return 1
    span_ns = float(records["t_ns"][-1] - records["t_ns"][0])
    if span_ns <= 0:
        return 1
    rate_hz = (len(records) - 1) * 1e9 / span_ns
    return max(1, math.ceil(rate_hz / MAX_RATE_HZ - 1e-9))


def start_bridge(
    daemon_getter: Any, schema: TickSchema, *, authenticate: Authenticate, host: str, port: int
) -> FoxgloveBridge:
    """A bridge following ``daemon_getter()``'s rig (the daemon exists once the app's lifespan ran),
    open to clients whose key ``authenticate`` accepts (the REST API's own check)."""

    def source() -> tuple[str, str] | None:
        daemon = daemon_getter()
        if daemon is None:
            return None
        try:
            ring: tuple[str, str] | None = daemon.rig.active_ring()
        except LabError:  # the rig is not open (the daemon is starting or stopping)
            return None
        return ring

    return FoxgloveBridge(source, schema, authenticate=authenticate, host=host, port=port)


def cart_layout() -> dict[str, Any]:
    """A Foxglove layout of the live scope's panels on ``/tick`` (docs/foxglove-cart-layout.json).

    One Plot panel per scope panel (a 10 s following window, by receive time, so the same layout shows
    a live run and an MCAP log), and the raw message beside them.
    """
    from labd.config import load_config
    from labd.dashboard.scope import FIELD_LABELS, live_scope

    config: dict[str, Any] = {}
    plots: list[str] = []
    for i, panel in enumerate(live_scope(load_config()), start=1):  # the lab cart's scope
        key = f"Plot!labd{i}"
        plots.append(key)
        config[key] = {
            "title": f"{panel.title} [{panel.unit}]",
            "paths": [
                {
                    "value": f"{TOPIC}.{field}",
                    "enabled": True,
                    "timestampMethod": "receiveTime",
                    "label": FIELD_LABELS.get(field, field),
                }
                for field in panel.fields
            ],
            "showXAxisLabels": True,
            "showYAxisLabels": True,
            "showLegend": True,
            "legendDisplay": "floating",
            "showPlotValuesInLegend": True,
            "isSynced": True,
            "xAxisVal": "timestamp",
            "followingViewWidth": 10,
            "sidebarDimension": 240,
        }
    raw = "RawMessages!labd"
    config[raw] = {"topicPath": TOPIC, "diffEnabled": False, "diffMethod": "custom", "diffTopicPath": ""}

    def column(keys: list[str]) -> Any:
        if len(keys) == 1:
            return keys[0]
        half = len(keys) // 2
        return {"first": column(keys[:half]), "second": column(keys[half:]), "direction": "column"}

    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"first": column(plots), "second": raw, "direction": "row", "splitPercentage": 72},
    }
