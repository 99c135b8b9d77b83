"""The daemon's ``[api]`` block: where ``labd serve`` listens and who may do what (owned by ``labd/api``)."""

from __future__ import annotations

from pydantic import field_validator

from labd.core.section import Section, q


class ApiConfig(Section):
    """The REST API of ``labd serve`` and the defaults of the ``labd runs …`` client."""

    host: str = q("127.0.0.1", "address to bind; loopback unless the lab network is trusted")
    port: int = q(8400, "TCP port", ge=1, le=65535)
    token_file: str = q(
        "~/.config/labd/token", "file holding the bearer token (create it with `labd token new`)"
    )
    public_read: bool = q(False, "bool: read-only endpoints (GET) answer without a token")
    cors_origins: list[str] = q([], "browser origins allowed by CORS; empty = CORS off")
    live_rate_hz: float = q(50.0, "Hz: decimation of the live stream", gt=0, le=200)
    watchdog: bool = q(True, "bool: ping systemd's watchdog while the loop and the API are healthy")
    max_runs_listed: int = q(200, "runs kept in the daemon's history", ge=1, le=100_000)
    # 64 KiB decodes and validates in ~1 ms: a flood of maximum-size bodies cannot hold up /estop
    # (bench/api.py measures it); a longer trajectory table goes in trajectory_dir and is named
    max_body_bytes: int = q(
        65536, "bytes: largest request body (413 beyond; never buffered past it)", ge=1024, le=64 * 2**20
    )
    trajectory_dir: str = q(
        "trajectories", "directory of trajectory tables (NAME.csv, columns t_s,x_m) a run request may name"
    )
    max_trajectory_points: int = q(
        10000, "rows a trajectory table may have (uploaded or named)", ge=2, le=100_000
    )
    foxglove_port: int = q(0, "TCP port of the Foxglove stream of live ticks; 0 = off", ge=0, le=65535)

    @field_validator("host")
    @classmethod
    def _host_not_empty(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("api.host must not be empty (use 127.0.0.1 for loopback only)")
        return value.strip()


class StateConfig(Section):
    """The daemon's own state: one SQLite database of users, the audit trail and the run queue."""

    dir: str = q(
        "",
        "directory of the daemon's database; empty = $STATE_DIRECTORY (systemd StateDirectory=), "
        "else ~/.local/state/labd",
    )
    # the audit trail grows with every request: a cap keeps the disk's room for the run logs
    max_bytes: int = q(
        0,
        "bytes: largest size of the daemon's database (writes past it are refused, 503); 0 = no cap",
        ge=0,
        le=2**44,
    )
