"""The files the daemon and the CLI find are opened safely: real symlinks, real FIFOs (os.mkfifo), a real
`labd serve` on loopback and real `labd` subprocesses. A link is never followed, a FIFO never blocks, a
device is never read as a table, and the daemon writes only into folders it made itself."""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from dashboard_support import Served, labd_serve

from logs.reader import open_log

pytestmark = pytest.mark.slow

DATA = Path(__file__).resolve().parent / "data"
LAB_LOG = DATA / "lab-cart-c36f5ce.mcap"  # a finished run (done)
CH3_LOG = DATA / "chapter3-cart-c36f5ce.mcap"
SECRET = b"root:x:0:0:a file outside log.dir that must never be served\n"


def _run_id(path: Path) -> str:
    return open_log(path).run_metadata["run_id"]


@pytest.fixture(scope="module")
def outside(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder beside log.dir holding what the links point at."""
    out = tmp_path_factory.mktemp("outside")
    (out / "secret.txt").write_bytes(SECRET)
    shutil.copy(CH3_LOG, out / "elsewhere.mcap")
    (out / "dir").mkdir()
    return out


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory, outside: Path) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("files")
    runs = tmp / "runs"
    runs.mkdir()
    shutil.copy(LAB_LOG, runs / "lab.mcap")  # a real log: still listed
    os.symlink(outside / "secret.txt", runs / "leak.mcap")
    os.symlink(outside / "elsewhere.mcap", runs / "elsewhere.mcap")  # a complete labd log, behind a link
    os.mkfifo(runs / "fifo.mcap")  # opened blocking, this hung the start-up
    with labd_serve(tmp) as s:
        yield s


def _serve_log(served: Served) -> str:
    return (served.runs_dir.parent / "serve.log").read_text(encoding="utf-8", errors="replace")


def test_links_and_fifos_in_the_log_folder_are_skipped_at_start_up_with_one_warning(served: Served) -> None:
    warnings = [ln for ln in _serve_log(served).splitlines() if "log.dir: skipped" in ln]
    assert len(warnings) == 1, warnings
    for name in ("leak.mcap (a symbolic link)", "elsewhere.mcap (a symbolic link)", "fifo.mcap (a FIFO)"):
        assert name in warnings[0]
    with served.client() as c:
        listed = {r["run_id"] for r in c.get("/runs").json()["runs"]}
        assert _run_id(LAB_LOG) in listed
        assert "leak" not in listed and "fifo" not in listed and _run_id(CH3_LOG) not in listed
        for run_id in ("leak", "fifo", _run_id(CH3_LOG)):
            r = c.get(f"/runs/{run_id}/log")
            assert r.status_code == 404 and SECRET not in r.content


def test_a_finished_log_replaced_by_a_link_is_neither_served_nor_complete(
    served: Served, outside: Path
) -> None:
    run_id = _run_id(LAB_LOG)
    log = served.runs_dir / "lab.mcap"
    with served.client() as c:
        good = c.get(f"/runs/{run_id}/log")
        assert good.status_code == 200 and good.content == LAB_LOG.read_bytes()  # bit-exact, from the fd
        assert good.headers["content-length"] == str(LAB_LOG.stat().st_size)
        saved = log.with_name("lab.saved")
        log.rename(saved)
        os.symlink(outside / "secret.txt", log)
        try:
            r = c.get(f"/runs/{run_id}/log")
            assert r.status_code == 404 and SECRET not in r.content, r.text
            assert c.get(f"/runs/{run_id}").json()["log_state"] == "missing"
            os.unlink(log)
            os.mkfifo(log)  # a FIFO in its place answers at once too
            r = c.get(f"/runs/{run_id}/log", timeout=10)
            assert r.status_code == 404
        finally:
            log.unlink()
            saved.rename(log)
        assert c.get(f"/runs/{run_id}").json()["log_state"] == "complete"


def test_a_plots_folder_that_is_a_link_is_refused_and_nothing_is_written_through_it(
    served: Served, outside: Path
) -> None:
    run_id = _run_id(LAB_LOG)
    plots = served.runs_dir / "plots"
    plots.mkdir(exist_ok=True)
    os.symlink(outside / "dir", plots / run_id)
    try:
        with served.client() as c:
            r = c.get(f"/runs/{run_id}/plots")
            assert r.status_code == 409, r.text
            assert "symbolic link" in r.json()["message"]
            r = c.post(f"/runs/{run_id}/replay", json={"set": {"controller.dla.gamma": 2.0}})
            assert r.status_code == 409, r.text
    finally:
        os.unlink(plots / run_id)
    assert list((outside / "dir").iterdir()) == []


def test_a_link_inside_a_runs_plot_folder_is_neither_listed_nor_served(served: Served, outside: Path) -> None:
    run_id = _run_id(LAB_LOG)
    with served.client() as c:
        r = c.get(f"/runs/{run_id}/plots")
        assert r.status_code == 200, r.text
        names = r.json()["plots"]
        assert names and all(n.endswith(".png") for n in names)
        png = c.get(f"/runs/{run_id}/plots/{names[0]}")
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
        assert png.content == (served.runs_dir / "plots" / run_id / names[0]).read_bytes()
        os.symlink(outside / "secret.txt", served.runs_dir / "plots" / run_id / "evil.png")
        os.mkfifo(served.runs_dir / "plots" / run_id / "fifo.png")
        assert "evil.png" not in c.get(f"/runs/{run_id}/plots").json()["plots"]
        for name in ("evil.png", "fifo.png"):
            r = c.get(f"/runs/{run_id}/plots/{name}", timeout=10)
            assert r.status_code == 404 and SECRET not in r.content


def test_a_replay_into_a_full_log_folder_is_a_one_line_refusal_not_a_500(served: Served) -> None:
    """A full disk, as the daemon sees it: RLIMIT_FSIZE on the serving process fails its PNG write."""
    run_id = _run_id(LAB_LOG)
    log_size = (served.runs_dir.parent / "serve.log").stat().st_size
    limit = log_size + 8192  # room for log lines; a difference plot is tens of kB
    soft, hard = resource.prlimit(served.proc.pid, resource.RLIMIT_FSIZE)
    resource.prlimit(served.proc.pid, resource.RLIMIT_FSIZE, (limit, hard))  # the soft limit: undone below
    try:
        with served.client() as c:
            r = c.post(f"/runs/{run_id}/replay", json={"set": {"controller.dla.gamma": 2.0}})
    finally:
        resource.prlimit(served.proc.pid, resource.RLIMIT_FSIZE, (soft, hard))
    # a full disk fails whichever write comes first: the audit trail's, written before anything is done
    # (503, naming the state database), or, where the database still had room, the plot's (409)
    assert r.status_code in (409, 503), r.text
    message = r.json()["message"]
    assert "\n" not in message
    if r.status_code == 409:
        assert "cannot write the replay's plot in log.dir" in message
    else:
        assert "the audit trail cannot be written" in message and "labd.sqlite3" in message
    assert "Traceback" not in _serve_log(served)
    assert not list(served.runs_dir.rglob("*replay*.png.tmp*"))  # no partial plot left behind
    with served.client() as c:  # the daemon goes on, and the log stays readable
        assert c.get(f"/runs/{run_id}/log").content == LAB_LOG.read_bytes()


# --- the command line -------------------------------------------------------------------------------


def _labd(*args: str, cwd: Path, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """`labd ARGS` with its address space capped (a command reading /dev/zero must fail, not eat the PC)."""

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))

    return subprocess.run(
        [sys.executable, "-m", "labd.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=cap,
        stdin=subprocess.DEVNULL,
    )


@pytest.fixture
def odd_files(tmp_path: Path) -> Path:
    os.mkfifo(tmp_path / "fifo.mcap")
    os.mkfifo(tmp_path / "fifo.csv")
    os.mkfifo(tmp_path / "fifo.toml")
    (tmp_path / "secret.txt").write_bytes(SECRET)
    os.symlink(tmp_path / "secret.txt", tmp_path / "link.csv")
    shutil.copy(LAB_LOG, tmp_path / "real.mcap")
    os.symlink(tmp_path / "real.mcap", tmp_path / "link.mcap")
    return tmp_path


@pytest.mark.parametrize("command", [("logs", "info"), ("logs", "recover"), ("replay",)])
@pytest.mark.parametrize(("name", "why"), [("fifo.mcap", "a FIFO"), ("link.mcap", "a symbolic link")])
def test_log_commands_refuse_a_fifo_or_link_at_once(
    odd_files: Path, command: tuple[str, ...], name: str, why: str
) -> None:
    started = time.monotonic()
    proc = _labd(*command, name, cwd=odd_files)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0] and why in lines[0], proc.stderr
    assert time.monotonic() - started < 30


@pytest.mark.parametrize(
    ("path", "why"),
    [("/dev/zero", "a device"), ("fifo.csv", "a FIFO"), ("link.csv", "a symbolic link")],
)
def test_a_trajectory_table_must_be_a_regular_file_of_bounded_size(
    odd_files: Path, path: str, why: str
) -> None:
    proc = _labd(
        "run", "trajectory", "--fast", "--duration", "1",
        "--set", "trajectory.kind=csv", "--set", f"trajectory.csv_path={path!r}",
        cwd=odd_files,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "trajectory.csv_path" in lines[0] and why in lines[0], proc.stderr
    assert "bytes" in lines[0] and SECRET.decode() not in proc.stderr


def test_a_table_larger_than_the_cap_is_refused_before_it_is_parsed(tmp_path: Path) -> None:
    big = tmp_path / "big.csv"
    with big.open("w") as f:
        f.write("t_s,x_m\n")
        row = "0.000000000000001,0.000000000000001\n"
        f.write(row * (6_400_000 // len(row) + 2))
    proc = _labd(
        "run", "trajectory", "--fast", "--duration", "1",
        "--set", "trajectory.kind=csv", "--set", f"trajectory.csv_path={str(big)!r}",
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "more than the 6400000 allowed" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_config_file_that_is_a_fifo_is_refused_at_once(odd_files: Path) -> None:
    proc = _labd("config", "check", "--config", "fifo.toml", cwd=odd_files)
    assert proc.returncode == 2 and "a FIFO" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_parameter_set_or_a_study_spec_that_is_a_fifo_is_refused_at_once(odd_files: Path) -> None:
    (odd_files / "params").mkdir()
    os.mkfifo(odd_files / "params" / "lab-v1.toml")
    proc = _labd("params", "show", "lab-v1", "--set", 'params.dir="params"', cwd=odd_files)
    assert proc.returncode == 2 and "a FIFO" in proc.stderr and "lab-v1" in proc.stderr, proc.stderr
    proc = _labd("sweep", "fifo.toml", "--out", "study", cwd=odd_files)
    assert proc.returncode == 2 and "study spec" in proc.stderr and "a FIFO" in proc.stderr, proc.stderr
