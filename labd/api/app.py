"""The app factory: routers, error handlers, CORS, and the lifespan that owns the rig."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.concurrency import run_in_threadpool

from labd import __version__
from labd.api.auditing import AuditGate, AuditLayer
from labd.api.auth import KeyCheck
from labd.api.bodies import parse_body
from labd.api.catalogue import CatalogueSync
from labd.api.daemon import Daemon, RigFactory, default_rig_factory
from labd.api.deps import BEARER_SCHEME, Access
from labd.api.errors import install_error_handlers
from labd.api.guard import RequestGuard
from labd.api.notify import Notifier
from labd.api.queue import QueueRunner
from labd.api.routes import audit, live, rig, safety, users
from labd.api.routes.queue import build_queue_router
from labd.api.routes.runs import build_runs_router, request_adapter
from labd.config import LabConfig
from labd.core.errors import LabError
from labd.dashboard import routes as dashboard
from labd.runkinds import load_run_kinds
from labd.state.audit import AuditTrail
from labd.state.catalogue import Catalogue
from labd.state.db import Database, StateError, state_dir
from labd.state.queue import RunQueue
from labd.state.recovery import open_state
from labd.state.users import Users

log = logging.getLogger("labd.api")

#: how often the event loop proves it is alive to the watchdog logic
HEARTBEAT_S = 0.5


def create_app(
    config: LabConfig,
    *,
    token: str,
    notifier: Notifier | None = None,
    rig_factory: RigFactory = default_rig_factory,
) -> FastAPI:
    """The labd REST API for one rig. The rig opens in the lifespan, before the first request."""
    kinds = load_run_kinds()
    notifier = notifier or Notifier(address="")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        db = await run_in_threadpool(_open_state, app, config)
        daemon = Daemon(config, kinds, rig_factory=rig_factory, notifier=notifier)
        app.state.daemon = daemon
        try:
            await run_in_threadpool(daemon.start)
        except Exception as err:
            app.state.startup_error = (
                str(err) if isinstance(err, LabError) else f"{type(err).__name__}: {err}"
            )
            await run_in_threadpool(daemon.close)
            if db is not None:
                db.close()
            raise
        if db is not None:
            sync = CatalogueSync(daemon, Catalogue(db))
            try:
                sync.start()
            except StateError as err:
                log.error("%s; the run catalogue is off until it is fixed", err)
            else:
                app.state.catalogue, app.state.catalogue_sync = sync.catalogue, sync
            adapter = request_adapter(kinds)
            try:
                queue = QueueRunner(daemon, RunQueue(db), lambda raw: parse_body(raw, adapter))
            except StateError as err:
                app.state.state_error = str(err)
                log.error("%s; the run queue is off until it is fixed", err)
            else:
                app.state.queue = queue
                queue.start()
        heartbeat = asyncio.create_task(_heartbeat(daemon))
        app.state.started = True
        notifier.status(f"rig {config.backend!r} open at 0 V")  # READY=1 once the socket listens
        try:
            yield
        finally:
            notifier.stopping("stopping: active run to 0 V, log finished")
            heartbeat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await heartbeat
            if app.state.queue is not None:
                await run_in_threadpool(app.state.queue.close)
            await run_in_threadpool(daemon.close)
            if app.state.catalogue_sync is not None:  # after the daemon: the last run's end is written
                await run_in_threadpool(app.state.catalogue_sync.close)
            if db is not None:
                db.close()

    app = FastAPI(
        title="labd",
        version=__version__,
        summary="Hardware-in-the-loop lab daemon for underactuated rigs",
        description=(
            "Start runs, watch them live, stop them, fetch their MCAP logs. Every endpoint but `/health` "
            "needs `Authorization: Bearer <key>`: a user's key (`labd users add`) or the token file's "
            "(`labd token new`, an admin key). Each operation names the role it needs in `x-labd-role` "
            "(viewer < operator < admin)."
        ),
        lifespan=lifespan,
    )
    access = Access(token=token, public_read=config.api.public_read)
    app.state.access = access
    app.state.audit = None
    app.state.queue = None
    app.state.catalogue = None
    app.state.catalogue_sync = None
    app.state.state_error = None
    app.state.recovery = None
    app.state.state_failure = None
    app.state.config = config
    app.state.started = False
    install_error_handlers(app, set(kinds))
    runs_router, body_schemas = build_runs_router(kinds)
    app.include_router(runs_router)
    app.include_router(safety.router)
    app.include_router(rig.router)
    app.include_router(live.router)
    app.include_router(users.router)
    app.include_router(audit.router)
    app.include_router(build_queue_router(kinds))
    app.include_router(dashboard.router)  # the browser dashboard at / (docs/dashboard.md)
    if config.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=config.api.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )

    def estop_now() -> None:
        daemon: Daemon | None = getattr(app.state, "daemon", None)
        if daemon is not None:
            daemon.estop_request()

    def keys() -> KeyCheck:
        current: Access = app.state.access
        return current.keys

    # inside the guard (it knows who asks): a state change runs only once its audit entry is committed
    app.add_middleware(AuditGate, trail=lambda: app.state.audit, missing=lambda: app.state.state_failure)
    # stamps arrival, decides who is asking, latches an e-stop at once, caps bodies before anything
    # reads them
    app.add_middleware(RequestGuard, max_body_bytes=config.api.max_body_bytes, keys=keys, estop_now=estop_now)
    # outermost: it only holds the response back until the entry is committed
    app.add_middleware(AuditLayer, trail=lambda: app.state.audit)
    _add_schemas(app, body_schemas)
    return app


def _open_state(app: FastAPI, config: LabConfig) -> Database | None:
    """The state database (users, audit), a damaged one moved aside (labd.state.recovery). Without it
    the token file is the only key and nothing but the e-stop changes state, and it says so."""
    try:
        db, app.state.recovery = open_state(state_dir(config.state.dir), max_bytes=config.state.max_bytes)
    except StateError as err:
        app.state.state_error, app.state.state_failure = str(err), err
        log.error(
            "%s; only the token file's key works and every request but the e-stop that would change state "
            "is refused (503) until it is fixed",
            err,
        )
        return None
    users = Users(db)
    app.state.access = Access(token=app.state.access.token, public_read=config.api.public_read, users=users)
    app.state.audit = AuditTrail(db)
    return db


def _add_schemas(app: FastAPI, schemas: dict[str, Any]) -> None:
    """OpenAPI components for the request models of the hand-documented ``POST /runs`` body, and each
    operation's role (``x-labd-role``: viewer, operator, admin, or public) with the bearer scheme."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            components = schema.setdefault("components", {})
            for name, definition in schemas.items():
                components.setdefault("schemas", {}).setdefault(name, definition)
            _add_roles(schema)
        return app.openapi_schema or generate()

    app.openapi = openapi  # type: ignore[method-assign]


def _add_roles(schema: dict[str, Any]) -> None:
    """``x-labd-role`` of each operation, from the role its bearer requirement lists (none: public)."""
    for item in schema.get("paths", {}).values():
        for operation in item.values():
            roles = [r for req in operation.get("security", ()) for r in req.get(BEARER_SCHEME, ())]
            operation["x-labd-role"] = roles[-1] if roles else "public"


async def _heartbeat(daemon: Daemon) -> None:
    while True:
        daemon.api_alive_at = time.monotonic()
        await asyncio.sleep(HEARTBEAT_S)
