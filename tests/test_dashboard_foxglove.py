"""`labd serve --foxglove PORT`: a foxglove.websocket.v1 client subscribes to /tick during a real run and
decodes what it receives with the schema the server advertised; every message is a tick of the run's log."""

from __future__ import annotations

import base64
import json
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cart_schema import TICK_SCHEMA_DATA
from dashboard_support import Served, labd_serve
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from labd.assembly import schema_for
from labd.config import load_config
from labd.dashboard.foxglove import cart_layout
from logs.reader import open_log
from logs.tickcodec import TICK_SCHEMA_NAME, schema_data

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

RATE_HZ = 400.0
RUN_S = 2.0
LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-cart-layout.json"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with labd_serve(tmp_path_factory.mktemp("fox"), foxglove=True) as s:
        yield s


def _message_class(schema_b64: str) -> type:
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(TICK_SCHEMA_NAME))


def test_a_websocket_client_receives_and_decodes_the_live_ticks(served: Served) -> None:
    assert served.foxglove_port is not None
    with connect(
        f"ws://127.0.0.1:{served.foxglove_port}/?token={served.token}",
        subprotocols=["foxglove.websocket.v1"],
        open_timeout=20,
    ) as ws:
        assert ws.subprotocol == "foxglove.websocket.v1"
        channel = None
        deadline = time.monotonic() + 20
        while channel is None and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=20))
            if msg["op"] == "advertise":
                channel = next((c for c in msg["channels"] if c["topic"] == "/tick"), None)
        assert channel is not None, "no /tick channel advertised"
        assert (channel["encoding"], channel["schemaEncoding"], channel["schemaName"]) == (
            "protobuf", "protobuf", TICK_SCHEMA_NAME,
        )  # fmt: skip
        # the MCAP /tick schema of the served config, byte for byte
        assert base64.b64decode(channel["schema"]) == schema_data(schema_for(load_config()).fields)
        tick_cls = _message_class(channel["schema"])
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))

        with served.client() as c:
            r = c.post("/runs", json={"kind": "trajectory", "duration_s": RUN_S, "rate_hz": RATE_HZ})
            assert r.status_code == 201, r.text
            run_id = r.json()["run_id"]
        received: list[tuple[int, object]] = []
        end = time.monotonic() + RUN_S * 6 + 10
        while time.monotonic() < end:
            try:
                frame = ws.recv(timeout=1.0)
            except TimeoutError:  # a second without ticks: the run has ended (or not begun)
                with served.client() as c:
                    if received and c.get("/rig").json()["active_run"] is None:
                        break
                continue
            if isinstance(frame, str):
                continue
            op, sub_id, log_time = struct.unpack_from("<BIQ", frame, 0)
            assert (op, sub_id) == (0x01, 7)  # message data on our subscription
            message = tick_cls.FromString(frame[13:])
            received.append((log_time, message))
    served.wait_idle()

    ticks = open_log(served.runs_dir / f"{run_id}.mcap").ticks()
    assert len(received) >= 0.6 * len(ticks), (len(received), len(ticks))  # live, most of the run
    by_t = {int(t): i for i, t in enumerate(ticks["t_ns"])}
    names = ticks.dtype.names or ()
    for _, msg in received:
        i = by_t[msg.t_ns]  # type: ignore[attr-defined]
        for name in names:
            assert getattr(msg, name) == ticks[name][i], name  # exactly the logged tick
    log_times = np.array([t for t, _ in received], dtype=np.int64)
    t_ns = np.array([m.t_ns for _, m in received], dtype=np.int64)  # type: ignore[attr-defined]
    assert np.all(np.diff(t_ns) > 0)  # in order, no tick twice
    # log times are wall-clock ns (Foxglove's receive time): t_ns plus one fixed offset per run
    assert np.ptp(log_times - t_ns) == 0
    assert abs(int(log_times[0]) - time.time_ns()) < 120e9


def _log_tick_schema(path: Path) -> bytes:
    """The /tick schema the run's MCAP log carries, read with the mcap library's own reader."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    channel = next(c for c in summary.channels.values() if c.topic == "/tick")
    return bytes(summary.schemas[channel.schema_id].data)


def test_a_run_of_another_laws_layout_is_advertised_with_its_own_schema(served: Served) -> None:
    """The served config runs the DLA; an LQR run writes its gain terms, not K_D and s (docs/logs.md).
    Before that run's first tick /tick is advertised anew with the schema its log carries, and a client
    that subscribes to it decodes exactly the logged ticks."""
    dla = schema_data(schema_for(load_config()).fields)
    with connect(
        f"ws://127.0.0.1:{served.foxglove_port}/?token={served.token}",
        subprotocols=["foxglove.websocket.v1"],
        open_timeout=20,
    ) as ws:
        channels: dict[int, dict[str, object]] = {}
        while not channels:
            msg = json.loads(ws.recv(timeout=20))
            if msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"] if c["topic"] == "/tick"})
        first = next(iter(channels.values()))
        assert base64.b64decode(str(first["schema"])) == dla
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": first["id"]}]}))
        with served.client() as c:
            body = {"kind": "trajectory", "controller": "lqr", "duration_s": RUN_S, "rate_hz": RATE_HZ}
            r = c.post("/runs", json=body)
            assert r.status_code == 201, r.text
            run_id = r.json()["run_id"]
        ops: list[str] = []
        lqr: dict[str, object] | None = None
        received: list[object] = []
        end = time.monotonic() + RUN_S * 6 + 10
        while time.monotonic() < end:
            try:
                frame = ws.recv(timeout=1.0)
            except TimeoutError:
                with served.client() as c:
                    if received and c.get("/rig").json()["active_run"] is None:
                        break
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                ops.append(msg["op"])
                if msg["op"] == "advertise" and lqr is None:
                    lqr = next(c for c in msg["channels"] if c["topic"] == "/tick")
                    sub = {"id": 2, "channelId": lqr["id"]}
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                continue
            _, sub_id, _ = struct.unpack_from("<BIQ", frame, 0)
            assert sub_id == 2, "a tick of the LQR run on the DLA's channel"
            assert lqr is not None
            received.append(_message_class(str(lqr["schema"])).FromString(frame[13:]))
    served.wait_idle()

    log_path = served.runs_dir / f"{run_id}.mcap"
    assert ops[:2] == ["unadvertise", "advertise"], ops
    assert lqr is not None and base64.b64decode(str(lqr["schema"])) == _log_tick_schema(log_path) != dla
    ticks = open_log(log_path).ticks()
    names = ticks.dtype.names or ()
    assert "K_D" not in " ".join(names) and "s_norm" not in names  # the LQR's record, not the DLA's
    assert len(received) >= 0.5 * len(ticks), (len(received), len(ticks))
    by_t = {int(t): i for i, t in enumerate(ticks["t_ns"])}
    for msg in received:
        i = by_t[msg.t_ns]  # type: ignore[attr-defined]
        assert all(getattr(msg, n) == ticks[n][i] for n in names)


def _first_op(ws: object) -> dict[str, object]:
    msg: dict[str, object] = json.loads(ws.recv(timeout=20))  # type: ignore[attr-defined]
    return msg


@pytest.mark.parametrize("offer", ["none", "wrong query", "wrong subprotocol", "empty query"])
def test_a_client_without_the_api_key_is_refused_before_any_channel(served: Served, offer: str) -> None:
    """The handshake is answered 401: the client never reaches the advertise message."""
    url = f"ws://127.0.0.1:{served.foxglove_port}/"
    protocols = ["foxglove.websocket.v1"]
    if offer == "wrong query":
        url += "?token=" + served.token[:-1] + ("A" if served.token[-1] != "A" else "B")
    elif offer == "empty query":
        url += "?token="
    elif offer == "wrong subprotocol":
        protocols.append("labd.token.not-the-token-at-all")
    with pytest.raises(InvalidStatus) as refused:
        connect(url, subprotocols=protocols, open_timeout=20)  # type: ignore[arg-type]
    assert refused.value.response.status_code == 401


def test_the_key_as_a_subprotocol_opens_the_stream(served: Served) -> None:
    with connect(
        f"ws://127.0.0.1:{served.foxglove_port}/",
        subprotocols=["foxglove.websocket.v1", f"labd.token.{served.token}"],  # type: ignore[list-item]
        open_timeout=20,
    ) as ws:
        assert ws.subprotocol == "foxglove.websocket.v1"
        ops = [_first_op(ws)["op"], _first_op(ws)["op"]]
        assert ops == ["serverInfo", "advertise"]


def test_a_bad_client_message_is_one_log_line_without_its_content(served: Served) -> None:
    marker = "SECRET-PAYLOAD-7f3a"
    nested = "[" * 100_000 + f'"{marker}"' + "]" * 100_000  # json.loads gives up (RecursionError)
    log_file = served.runs_dir.parent / "serve.log"
    before = log_file.read_bytes()
    with connect(
        f"ws://127.0.0.1:{served.foxglove_port}/?token={served.token}",
        subprotocols=["foxglove.websocket.v1"],
        open_timeout=20,
        max_size=None,
    ) as ws:
        _first_op(ws), _first_op(ws)
        ws.send(nested)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": marker}]}))
        ws.send(f"not json {marker}")
        statuses = [_first_op(ws) for _ in range(3)]
        assert all(s["op"] == "status" for s in statuses)
    deadline = time.monotonic() + 10
    expected = before.count(b"foxglove:") + 3
    while time.monotonic() < deadline and log_file.read_bytes().count(b"foxglove:") < expected:
        time.sleep(0.05)
    added = log_file.read_bytes()[len(before) :].decode("utf-8", "replace")
    assert marker not in added and "Traceback" not in added, added[:2000]
    lines = [ln for ln in added.splitlines() if "foxglove:" in ln]
    assert len(lines) >= 3 and all(len(ln) < 300 for ln in lines), lines
    assert any("RecursionError" in ln and "bytes" in ln for ln in lines), lines


def test_the_shipped_layout_is_the_scope_and_names_only_tick_fields() -> None:
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    assert layout == json.loads(json.dumps(cart_layout()))  # docs/ holds what the code generates
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(TICK_SCHEMA_DATA).file:
        pool.Add(fd)
    fields = {f.name for f in pool.FindMessageTypeByName(TICK_SCHEMA_NAME).fields}
    paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    assert paths and all(p.startswith("/tick.") and p.removeprefix("/tick.") in fields for p in paths)
    assert {"/tick.x_m", "/tick.x_d_m", "/tick.theta_rad", "/tick.s_norm", "/tick.bound_b"} <= set(paths)
