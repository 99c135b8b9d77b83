"""A finished run's PNG plots and "replay with changes", for the dashboard's Runs page.

Plots are drawn once per run from its MCAP log (``logs.plots.write_run_plots``) into
``<log.dir>/plots/<run_id>/``. A replay puts the log back through the observer and the law with
``section.key=value`` changes (``labd replay --rerun --set …``, ``labd.replay.rerun``) and draws the
difference plot: the logged command against the recomputed one, and their difference. Both run in a
worker thread, one at a time (matplotlib's pyplot is not thread-safe), and a replay is cut off after
:data:`REPLAY_LIMIT_S`.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import threading
import time
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any, BinaryIO

import numpy as np

from controllers import registry
from labd.api.history import log_root
from labd.core.errors import ConfigError, LabError, LogError
from labd.core.safefiles import create_in, names_in, open_dir, open_inside, own_dir
from logs.reader import open_log

#: a replay that takes longer than this is abandoned (a 60 s run at 1 kHz takes about a second)
REPLAY_LIMIT_S = 60.0

#: config sections a replay may change: what the observer and the law are built from
REPLAY_SECTIONS: frozenset[str] = frozenset(
    {"controller", "observer", "antistiction", "trajectory", "rig", "supervisor"}
)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,80}\.png$")
#: a run id that can name its plot folder (``labd.runs.new_run_id``'s, or a log file's stem)
_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
_plot_lock = threading.Lock()  # pyplot keeps global state: one figure-drawing thread at a time
_replay_lock = threading.Lock()


class PlotsRefused(LabError):
    """The run's plot folder cannot be used: not the daemon's own, or not writable (409)."""


class ReplayBusy(LabError):
    """Another replay is running (409)."""


class ReplayTooLong(LabError):
    """The replay ran past REPLAY_LIMIT_S (409: the log is too long to replay here)."""


def plots_dir(log_dir: Path, run_id: str) -> Path:
    return log_dir / "plots" / run_id


def plot_name_ok(name: str) -> bool:
    return bool(_NAME.match(name))


def _plots_fd(log_dir: Path, run_id: str) -> int:
    """The run's plot folder ``plots/<run_id>``, made by the daemon itself (a link or another user's
    folder there is refused: PlotsRefused)."""
    if not _RUN_ID.fullmatch(run_id):
        raise PlotsRefused(f"run id {run_id[:60]!r} cannot name a plot folder")
    try:
        return own_dir(log_dir, PurePath("plots", run_id))
    except OSError as err:
        raise PlotsRefused(f"cannot use log.dir/plots/{run_id}: {err.strerror or err}") from err


def _fit_dir(log_path: Path, log_dir: Path) -> int | None:
    """The folder of a sysid run's fit plots beside its log (``<stem>-plots``), opened without links."""
    if log_path.parent != log_dir:
        return None
    try:
        return open_dir(log_dir, f"{log_path.stem}-plots")
    except OSError:
        return None


def run_plots(log_path: Path, log_dir: Path, run_id: str) -> list[str]:
    """The run's plot names (drawn on the first call), and the fit's plots of a sysid run beside its log."""
    from logs.plots import write_run_plots

    out = _plots_fd(log_dir, run_id)
    try:
        with _plot_lock:
            if ".complete" not in names_in(out):
                run = open_log(log_path, root=log_root(log_path, log_dir))
                try:
                    write_run_plots(run, plots_dir(log_dir, run_id), dir_fd=out)
                    os.close(create_in(out, ".complete"))
                except OSError as err:  # a read-only or full log folder: refused, not a 5xx
                    raise PlotsRefused(f"cannot write the run's plots in log.dir: {err}") from err
        own = [n for n in names_in(out) if n.endswith(".png") and not n.startswith("replay-")]
    finally:
        os.close(out)
    fit = _fit_dir(log_path, log_dir)
    if fit is None:
        return own
    try:
        return own + [n for n in names_in(fit) if n.endswith(".png")]
    finally:
        os.close(fit)


def find_plot(log_path: Path, log_dir: Path, run_id: str, name: str) -> int | None:
    """A read descriptor of the plot called ``name`` among the run's plots and its replays (None: no
    such plot, or not a regular file inside the daemon's folders)."""
    if not plot_name_ok(name) or not _RUN_ID.fullmatch(run_id):
        return None
    places = [PurePath("plots", run_id, name)]
    if log_path.parent == log_dir:
        places.append(PurePath(f"{log_path.stem}-plots", name))
    for relative in places:
        with contextlib.suppress(OSError):
            return open_inside(log_dir, relative)
    return None


def override_items(changes: Mapping[str, Any]) -> list[str]:
    """``{"controller.dla.gamma": 1.0}`` → ``["controller.dla.gamma=1.0"]``, checking each key's section."""
    items = []
    for key, value in changes.items():
        section = key.split(".", 1)[0]
        if "." not in key or section not in REPLAY_SECTIONS:
            raise ConfigError(
                f"set.{key}: not a section.key of {', '.join(sorted(REPLAY_SECTIONS))} "
                "(what the observer and the law are built from)"
            )
        if key == "controller.kind":  # by name, installed: a client never names code
            registry.check_installed(value, "set.controller.kind")
        items.append(f"{key}={json.dumps(value)}")  # JSON numbers, booleans, strings and arrays are TOML
    return items


def replay(log_path: Path, changes: Mapping[str, Any], log_dir: Path, run_id: str) -> dict[str, Any]:
    """Rerun the log with ``changes``; the rerun's figures and the difference plot's name."""
    from labd.replay import logged_config, rerun

    items = override_items(changes)
    if not _replay_lock.acquire(blocking=False):
        raise ReplayBusy("another replay is running; try again when it has finished")
    try:
        log = open_log(log_path, root=log_root(log_path, log_dir))
        logged_config(log, items)  # a bad key or value is a ConfigError naming it, before any work
        deadline = time.monotonic() + REPLAY_LIMIT_S

        def watch(done: int, total: int) -> None:
            if time.monotonic() > deadline:
                raise ReplayTooLong(
                    f"the replay passed {REPLAY_LIMIT_S:g} s at tick {done} of {total}: "
                    "replay this log with `labd replay --rerun --set …` instead"
                )

        result = rerun(log, items, progress=watch)
        ticks = log.ticks()
        out = _plots_fd(log_dir, run_id)
        try:
            names = names_in(out)
            number = sum(n.startswith("replay-") and n.endswith(".png") for n in names) + 1
            name = f"replay-{number}.png"
            with _plot_lock, os.fdopen(create_in(out, name), "wb") as f:
                write_difference_plot(ticks, result.records, items, f)
        except LogError:
            raise  # the log's own problem (no ticks), not the folder's
        except OSError as err:  # a read-only or full log folder: the replay is refused, not a 500
            raise PlotsRefused(f"cannot write the replay's plot in log.dir: {err.strerror or err}") from err
        finally:
            os.close(out)
        return {
            "overrides": items,
            "rerun": result.as_dict(),
            "volts_cmd_change": result.volts_cmd_change(ticks),
            "plot": name,
        }
    finally:
        _replay_lock.release()


def write_difference_plot(logged: np.ndarray, rerun: np.ndarray, items: list[str], out: BinaryIO) -> None:
    """The logged command against the recomputed one (top) and their difference (bottom)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    n = len(rerun)
    if n == 0:
        raise LogError("the log holds no ticks: nothing to replay")
    t0 = logged["t_ns"][0]
    t = (logged["t_ns"][:n] - t0) * 1e-9
    fig, (ax, ax_d) = plt.subplots(
        2, 1, figsize=(10.0, 5.6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    ax.plot(t, logged["volts_cmd"][:n], color="black", lw=0.9, label="logged command")
    ax.plot(
        t, rerun["volts_cmd"], color="tab:red", lw=0.9, ls="--", label="replayed with " + ", ".join(items)
    )
    ax.set_ylabel("command [V]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    ax.set_title("Replay with changes: the law's command on the same measurements")
    diff = rerun["volts_cmd"] - logged["volts_cmd"][:n]
    ax_d.plot(t, diff, color="tab:purple", lw=0.9)
    ax_d.axhline(0, color="0.5", lw=0.6)
    ax_d.set_ylabel("replayed − logged [V]")
    ax_d.set_xlabel("time [s]")
    ax_d.grid(alpha=0.3)
    ax_d.set_title(
        f"max |difference| {float(np.max(np.abs(diff))):.4g} V, RMS {float(np.sqrt(np.mean(diff**2))):.4g} V",
        fontsize=9,
        loc="left",
    )
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=110, format="png")
    finally:
        plt.close(fig)
