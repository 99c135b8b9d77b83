"""labd.core.memo: a remembered result is the computed one, bit for bit, and never a stale one."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from labd.core import memo


@pytest.fixture
def memo_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("LABD_MEMO_DIR", str(tmp_path / "memo"))
    memo.code_stamp.cache_clear()
    yield tmp_path / "memo"
    memo.code_stamp.cache_clear()


def test_a_second_call_returns_the_first_ones_value_bit_for_bit_without_computing(memo_dir: Path) -> None:
    calls: list[int] = []
    rng = np.random.default_rng(7)
    values = rng.standard_normal((50, 3)) * np.logspace(-300, 300, 50)[:, None]  # every exponent range

    def compute() -> dict[str, object]:
        calls.append(1)
        return {"a": values.copy(), "b": values.tolist()}

    first = memo.remembered("test", {"x": 1.5}, compute, code=("labd/core/memo.py",))
    again = memo.remembered("test", {"x": 1.5}, compute, code=("labd/core/memo.py",))
    assert len(calls) == 1 and len(list((memo_dir / "test").iterdir())) == 1
    assert again["a"].tobytes() == values.tobytes() and again["b"] == first["b"]
    assert np.array(again["b"]).tobytes() == values.tobytes()
    other = memo.remembered("test", {"x": 1.5000000000000002}, compute, code=("labd/core/memo.py",))
    assert len(calls) == 2 and other["a"].tobytes() == values.tobytes()  # another key: computed again


def test_an_edit_to_the_code_it_names_gives_a_new_entry_never_the_stale_one(
    memo_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "tree"
    (root / "pkg").mkdir(parents=True)
    source = root / "pkg" / "law.py"
    source.write_text("GAIN = 1\n")
    monkeypatch.setattr(memo, "_root", lambda: root)
    first = memo.remembered("law", "k", lambda: 1, code=("pkg",))
    source.write_text("GAIN = 22\n")  # another size, another time
    os.utime(source, ns=(1, 1))
    memo.code_stamp.cache_clear()
    assert first == 1 and memo.remembered("law", "k", lambda: 22, code=("pkg",)) == 22


def test_an_unreadable_or_foreign_entry_is_recomputed_and_replaced(memo_dir: Path) -> None:
    assert memo.remembered("bad", "k", lambda: "right", code=("labd/core/memo.py",)) == "right"
    (entry,) = (memo_dir / "bad").iterdir()
    entry.write_bytes(b"not a pickle")
    assert memo.remembered("bad", "k", lambda: "again", code=("labd/core/memo.py",)) == "again"
    assert memo.remembered("bad", "k", lambda: "never", code=("labd/core/memo.py",)) == "again"


def test_a_cache_that_cannot_be_written_still_gives_the_value(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("LABD_MEMO_DIR", str(blocker / "memo"))  # under a file: mkdir fails
    assert memo.remembered("x", 1, lambda: [1.25], code=("labd/core/memo.py",)) == [1.25]
