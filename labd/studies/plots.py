"""Study plots (PNG): each metric against each varied key, and a failure map.

A key whose values are not numbers (a list such as the observer poles, a choice of words) is plotted
by category.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from labd.studies.trial import FAILED


def _axis(values: Sequence[Any]) -> tuple[list[float], list[str] | None]:
    """Numbers as they are; anything else as category positions with their labels."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values], None
    labels = sorted({str(v) for v in values})
    pos = {s: i for i, s in enumerate(labels)}
    return [float(pos[str(v)]) for v in values], labels


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def write_study_plots(
    rows: Sequence[Mapping[str, Any]], varied: Sequence[str], metrics: Sequence[str], out_dir: Path
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    ok = [r for r in rows if r.get("status") != FAILED]
    for metric in metrics:
        for key in varied:
            pts = [(r[key], r[metric]) for r in ok if r.get(metric) is not None and r.get(key) is not None]
            fig, ax = plt.subplots(figsize=(6, 4))
            if pts:
                xs, labels = _axis([p[0] for p in pts])
                ax.plot(xs, [float(p[1]) for p in pts], "o", alpha=0.7)
                if labels is not None:
                    ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=7)
            ax.set_xlabel(key)
            ax.set_ylabel(metric)
            ax.set_title(f"{len(pts)} trials that ran to their end", fontsize=9)
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            path = out_dir / f"{_safe(metric)}__vs__{_safe(key)}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            paths.append(path)
    paths.append(_failure_map(rows, varied, out_dir, plt))
    return paths


def _failure_map(rows: Sequence[Mapping[str, Any]], varied: Sequence[str], out_dir: Path, plt: Any) -> Path:
    """Trials over the first two varied keys (or the first against the trial number), failed in red."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    kx = varied[0] if varied else "trial"
    ky = varied[1] if len(varied) > 1 else "trial"
    xs, xl = _axis([r.get(kx) for r in rows])
    ys, yl = _axis([r.get(ky) for r in rows])
    failed = [r.get("status") == FAILED for r in rows]
    for flag, colour, name in ((False, "tab:green", "ran to its end"), (True, "tab:red", "failed")):
        sel = [i for i, f in enumerate(failed) if f == flag]
        ax.scatter(
            [xs[i] for i in sel],
            [ys[i] for i in sel],
            c=colour,
            label=f"{name} ({len(sel)})",
            marker="x" if flag else "o",
            s=50,
        )
    if xl is not None:
        ax.set_xticks(range(len(xl)), xl, rotation=20, fontsize=7)
    if yl is not None:
        ax.set_yticks(range(len(yl)), yl, fontsize=7)
    ax.set_xlabel(kx)
    ax.set_ylabel(ky)
    ax.set_title(f"failure map: {sum(failed)} of {len(rows)} trials failed")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = out_dir / "failure_map.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
