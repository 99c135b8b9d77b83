"""Shared test fixtures. Every test module must leave no thread and no child process behind."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import hypothesis
import hypothesis.configuration
import hypothesis.database
import pytest
from dask_cluster import ExternalCluster


def _live_children() -> set[int]:
    """PIDs of this process's live (non-zombie) children, from /proc."""
    me = os.getpid()
    kids: set[int] = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # the command name may contain spaces and parentheses: fields start after the last ')'
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] != "Z" and int(fields[1]) == me and not _is_multiprocessing_helper(entry):
            kids.add(int(entry.name))
    return kids


def _is_multiprocessing_helper(proc: Path) -> bool:
    """multiprocessing's resource tracker and forkserver live as long as this process, by design."""
    try:
        cmdline = (proc / "cmdline").read_bytes()
    except OSError:
        return False
    return b"resource_tracker" in cmdline or b"forkserver" in cmdline


def _threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.is_alive()}


@pytest.fixture(autouse=True, scope="session")
def scratch_working_directory(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Relative defaults (log.dir = "runs", params.dir = "params") must neither read the parameter
    sets a lab made current in the checkout nor write logs into it."""
    before = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(before)


@pytest.fixture(autouse=True, scope="module")
def no_leaked_threads_or_processes() -> Iterator[None]:
    """Fail a module that leaks a thread or a child process (buses, servers, loop processes …)."""
    threads_before = _threads()
    children_before = _live_children()
    yield
    deadline = time.monotonic() + 3.0
    while True:
        leaked_threads = _threads() - threads_before
        leaked_children = _live_children() - children_before
        if not leaked_threads and not leaked_children:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.05)
    names = sorted(t.name for t in leaked_threads)
    pytest.fail(f"test module leaked threads {names} and child processes {sorted(leaked_children)}")


# --- Balancing the parallel phase -----------------------------------------------------------------
# `make test` hands whole modules to the xdist workers (`--dist loadfile`, so module fixtures are built
# once) in collection order (`--no-loadscope-reorder`). Handing the longest modules out first keeps the
# tail short: the last module a worker picks up is a quick one, so neither waits long on the other.
# Measured with `pytest -m "not realtime" -n auto --dist loadfile --durations=0`, summed per module
# (setup, call and teardown), the mean of two runs, longest first; a module missing from the list only
# runs later, after these, nothing else depends on it.
LONGEST_MODULES_FIRST = (
    "test_studies.py",
    "test_rigs_on_sensors.py",
    "test_rig_plugin.py",
    "test_tuning.py",
    "test_cli_fuzz.py",
    "test_rig_rolling_wheel_runs.py",
    "test_api_roles.py",
    "test_dla_lab.py",
    "test_dla_thesis.py",
    "test_sysid_fit.py",
    "test_studies_cluster.py",
    "test_daemon_files.py",
    "test_safety_loop.py",
    "test_can_security.py",
    "test_rig_ball_beam.py",
    "test_api_queue.py",
    "test_controller_plugins.py",
    "test_rig_rolling_wheel.py",
    "test_rigs.py",
    "test_dashboard_api.py",
)


@pytest.hookimpl(trylast=True)  # after pytest's own grouping by fixture
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """In an xdist worker, the longest modules first (a stable sort: each module's own order stays)."""
    if not hasattr(config, "workerinput"):
        return
    rank = {name: i for i, name in enumerate(LONGEST_MODULES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


# --- Hypothesis profiles ---------------------------------------------------------------------------
# "ci" (selected when CI is set): derandomised, so a fresh clone's run is repeatable; no example
# database; no deadline on a loaded machine. "dev": random, its database of failures kept in the user's
# cache, never in the checkout (pytest runs from the checkout, where Hypothesis would put .hypothesis).
_HYPOTHESIS_HOME = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "labd" / "hypothesis"
hypothesis.configuration.set_hypothesis_home_dir(_HYPOTHESIS_HOME)
hypothesis.settings.register_profile("ci", derandomize=True, database=None, deadline=None)
hypothesis.settings.register_profile(
    "dev", database=hypothesis.database.DirectoryBasedExampleDatabase(_HYPOTHESIS_HOME / "examples")
)
hypothesis.settings.load_profile("ci" if os.environ.get("CI") else "dev")


# --- SIGINT and child processes over the whole session -------------------------------------------
# Under `make test &`, nohup or a CI runner the suite starts with SIGINT ignored, and an ignored signal
# stays ignored across exec: every child (a sweep stopped with Ctrl-C, python-can's logger, a loop or
# writer process) would then ignore the SIGINT a test sends it. A Python handler that does nothing
# keeps this process deaf to SIGINT as its starter asked, while exec resets a handled signal to its
# default, so the children start as they would from a terminal.
def _ignore_sigint(signum: int, frame: object) -> None:
    """SIGINT was ignored when the run started: still ignored here, no longer in the children."""


#: set by a run that started with SIGINT ignored, so that its xdist workers (which exec starts with
#: SIGINT at its default) stay deaf to it as well
_SIGINT_IGNORED_ENV = "LABD_TESTS_SIGINT_IGNORED"


def _sigint_deaf_but_not_inherited() -> None:
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN or os.environ.get(_SIGINT_IGNORED_ENV) == "1":
        os.environ[_SIGINT_IGNORED_ENV] = "1"
        signal.signal(signal.SIGINT, _ignore_sigint)


_sigint_deaf_but_not_inherited()  # on import: in pytest's own process and in each xdist worker


_LEAKED_KEY = "leaked_children"


def _describe(pid: int) -> str:
    try:
        cmdline = (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return str(pid)
    command = cmdline.replace(b"\0", b" ").decode(errors="replace").strip()
    return f"{pid} ({command[:120]})"


def _reap_leftovers() -> list[str]:
    """Children still alive once every test is done (after a grace), described, then killed."""
    deadline = time.monotonic() + 3.0
    left = _live_children()
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = _live_children()
    described = [_describe(pid) for pid in sorted(left)]
    for pid in left:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return described


# trylast: in the controller, after xdist has shut its workers down; in a worker, still before xdist
# sends the worker's output (its hook wraps every other one)
@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run if any process a test started outlives the session (this process or a worker)."""
    leaked = _reap_leftovers()
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker: the controller decides the run's status
        workeroutput[_LEAKED_KEY] = leaked
        return
    leaked += _LEAKED_BY_WORKERS
    if leaked:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.ensure_newline()
            left = "; ".join(leaked)
            reporter.write_line(f"FAILED: child processes left behind by the session: {left}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


_LEAKED_BY_WORKERS: list[str] = []


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: object, error: object) -> None:
    """An xdist worker is done: keep what it found left behind."""
    _LEAKED_BY_WORKERS.extend(getattr(node, "workeroutput", {}).get(_LEAKED_KEY, []))


@pytest.fixture(scope="session")
def dask_cluster() -> Iterator[ExternalCluster]:
    """One scheduler and two workers for every ``--address`` test of the session (each start costs the
    workers' imports and numba's cache load)."""
    cluster = ExternalCluster.start()
    try:
        yield cluster
    finally:
        cluster.close()
