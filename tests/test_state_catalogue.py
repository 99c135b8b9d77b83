"""The run catalogue's SQL on a real SQLite file: every filter and sort walks an index (SQLite's own
query plan says so), pages that go on with ``after`` cover the list exactly once, and the in-memory
answer used when the database is unreadable agrees with SQL on every filter."""

from __future__ import annotations

import random
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from labd.state.catalogue import CURSOR, Catalogue, CatalogueEntry, RunFilter, select
from labd.state.db import MIGRATIONS, Database

USERS = ["ada", "bob", "cy"]
RIGS = ["lab-cart", "ball-beam"]
CONTROLLERS = ["dla", "lqr", "linear"]
STATUSES = ["done", "failed", "aborted", "running"]


def _entries(n: int, rng: random.Random) -> list[CatalogueEntry]:
    out = []
    for i in range(n):
        started = 1.7e9 + rng.randrange(n // 3) * 60.0  # many runs share a start: ties to break
        status = rng.choice(STATUSES)
        metrics = {"rms_volts": round(rng.random(), 2)} if rng.random() < 0.9 else {}  # some lack it
        label = f"{rng.choice(['night', 'course', 'Tune', 'Ärger_50%'])}-{rng.randrange(50)}"
        run_id = f"run-{i:05d}"
        out.append(
            CatalogueEntry(
                run_id=run_id, rig=rng.choice(RIGS), kind=rng.choice(["trajectory", "sysid"]),
                controller=rng.choice(CONTROLLERS), started_by=rng.choice(USERS), label=label,
                started_at=started, ended_at=None if status == "running" else started + rng.random() * 30,
                status=status, log_state="complete", metrics=metrics, doc={"run_id": run_id, "label": label},
            )
        )  # fmt: skip
    return out


@pytest.fixture(scope="module")
def filled(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Catalogue, list[CatalogueEntry]]]:
    db = Database.open(tmp_path_factory.mktemp("catalogue"))
    try:
        entries = _entries(3000, random.Random(7))
        catalogue = Catalogue(db)
        catalogue.upsert(entries)  # in order: the row ids run as the list does
        yield catalogue, entries
    finally:
        db.close()


def _filters() -> list[RunFilter]:
    """Each filter alone, each sort alone, and each filter with a metric sort."""
    alone = [
        RunFilter(rig="ball-beam"), RunFilter(user="bob"), RunFilter(status="failed"),
        RunFilter(kind="sysid"), RunFilter(controller="lqr"), RunFilter(label="ight-1"),
        RunFilter(since=1.7e9 + 30_000), RunFilter(until=1.7e9 + 3_000),
    ]  # fmt: skip
    sorts = [RunFilter(sort=s, descending=d) for s in ("started_at", "ended_at", "run_id", "rms_volts")
             for d in (True, False)]  # fmt: skip
    combined = [RunFilter(**{**f.__dict__, "sort": "rms_volts"}) for f in alone]
    return alone + sorts + combined


#: a step that reads the whole runs table (no index), or sorts every row the filter let through
FULL_SCAN = re.compile(r"^SCAN (r|runs|m|run_metrics)$")
FULL_SORT = "USE TEMP B-TREE FOR ORDER BY"


@pytest.mark.parametrize("wanted", _filters(), ids=lambda f: repr({k: v for k, v in f.__dict__.items() if v}))
def test_no_filter_nor_sort_reads_the_whole_runs_table(
    filled: tuple[Catalogue, list[CatalogueEntry]], wanted: RunFilter
) -> None:
    catalogue, _ = filled
    plan = catalogue.plan(wanted)
    assert plan and not [step for step in plan if FULL_SCAN.match(step)], plan
    assert FULL_SORT not in plan, plan  # a page is a walk down an index, stopped at its limit
    after = catalogue.query(RunFilter(**{**wanted.__dict__, "limit": 5}))
    if after:  # going on from a run is a range of the same index
        plan = catalogue.plan(RunFilter(**{**wanted.__dict__, "after": after[-1][CURSOR]}))
        assert not [step for step in plan if FULL_SCAN.match(step)] and FULL_SORT not in plan, plan


def _page_ids(page: list[dict[str, Any]]) -> list[str]:
    return [str(d["run_id"]) for d in page]


@pytest.mark.parametrize(
    "sort, descending",
    [("started_at", True), ("started_at", False), ("ended_at", True), ("ended_at", False),
     ("run_id", False), ("rms_volts", True), ("rms_volts", False)],
)  # fmt: skip
def test_pages_after_the_last_run_cover_the_list_once_in_order(
    filled: tuple[Catalogue, list[CatalogueEntry]], sort: str, descending: bool
) -> None:
    catalogue, entries = filled
    base = RunFilter(user="ada", controller="lqr", sort=sort, descending=descending)
    expected = _page_ids(select(entries, RunFilter(**{**base.__dict__, "limit": 500})))
    assert 100 < len(expected) < 500
    walked: list[str] = []
    after: int | None = None
    while True:
        page = catalogue.query(RunFilter(**{**base.__dict__, "limit": 37, "after": after}))
        walked += _page_ids(page)
        if len(page) < 37:
            break
        after = int(page[-1][CURSOR])
    assert walked == expected


def test_the_in_memory_answer_agrees_with_sql(filled: tuple[Catalogue, list[CatalogueEntry]]) -> None:
    catalogue, entries = filled
    rng = random.Random(11)
    for _ in range(300):
        f = RunFilter(
            rig=rng.choice([None, *RIGS]), user=rng.choice([None, *USERS]),
            status=rng.choice([None, *STATUSES]), controller=rng.choice([None, *CONTROLLERS]),
            label=rng.choice([None, "night", "TUNE-1", "e-4", "_5", "%", "0%-", "ä", "ÄRGER"]),
            since=rng.choice([None, 1.7e9 + rng.randrange(60_000)]),
            sort=rng.choice(["started_at", "ended_at", "run_id", "rms_volts", "no_such_metric"]),
            descending=rng.random() < 0.5, limit=rng.choice([1, 7, 50]), offset=rng.choice([0, 3, 40]),
        )  # fmt: skip
        assert _page_ids(catalogue.query(f)) == _page_ids(select(entries, f)), f


def test_an_older_catalogue_gets_the_new_indexes(tmp_path: Path) -> None:
    with sqlite3.connect(tmp_path / "labd.sqlite3") as conn:  # the file as labd wrote it before them
        for version, script in enumerate(MIGRATIONS[:4], start=1):
            conn.executescript(script)
            conn.execute(f"PRAGMA user_version = {version}")
    db = Database.open(tmp_path)
    try:
        assert db.version == len(MIGRATIONS)
        names = {r["name"] for r in db.read("SELECT name FROM sqlite_master WHERE type = 'index'")}
        assert {"runs_started", "runs_ended", "runs_controller_started"} <= names
    finally:
        db.close()
