"""The shipped example plugins installed for real: built as a package into a scratch target directory
(with its dist-info, so the ``labd.controllers`` entry points resolve) that is put on sys.path."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "controllers"
EXAMPLE_RIGS = Path(__file__).resolve().parent.parent / "examples" / "rigs"


@contextmanager
def example_plugins_installed(tmp: Path) -> Iterator[Path]:
    """pip-install examples/controllers (from a copy: a build never writes into the checkout)."""
    with _installed(EXAMPLES, tmp, "labd_example_controllers") as target:
        yield target


@contextmanager
def example_rigs_installed(tmp: Path) -> Iterator[Path]:
    """pip-install examples/rigs (the gantry crane, entry point group ``labd.rigs``) the same way."""
    with _installed(EXAMPLE_RIGS, tmp, "labd_example_rigs") as target:
        yield target


@contextmanager
def _installed(package: Path, tmp: Path, module: str) -> Iterator[Path]:
    src = tmp / "src"
    shutil.copytree(package, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = tmp / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-build-isolation",
            "--no-deps",
            "--no-cache-dir",
            "--disable-pip-version-check",
            "--target",
            str(target),
            str(src),
        ],
        check=True,
        capture_output=True,
        cwd=tmp,
    )
    sys.path.insert(0, str(target))
    try:
        yield target
    finally:
        sys.path.remove(str(target))
        for name in [m for m in sys.modules if m.startswith(module)]:
            del sys.modules[name]


#: plugins that go wrong on purpose, as a student's file (``--controller FILE.py:CLASS``): each is the
#: example LQR until its fault sets in (a stall, a flipped sign, a raise, NaN, twice the limit, a leak,
#: exit)
MISBEHAVING_LAWS = '''
import os
import time
from labd_example_controllers.lqr import LqrPlugin


class StallsOnce(LqrPlugin):
    name = "stalls"

    def __init__(self, rig, params):
        super().__init__(rig, self.Params())
        self.stalled = False

    def command(self, t_s, q, dq, desired):
        if t_s >= 1.0 and not self.stalled:
            self.stalled = True
            time.sleep(0.020)
        return super().command(t_s, q, dq, desired)


class SpinsHalfASecond(LqrPlugin):
    """At 1 s, a loop that never yields for 0.5 s (then it answers as the LQR again)."""
    name = "spins"

    def __init__(self, rig, params):
        super().__init__(rig, self.Params())
        self.spun = False

    def command(self, t_s, q, dq, desired):
        if t_s >= 1.0 and not self.spun:
            self.spun = True
            until = time.perf_counter() + 0.5
            while time.perf_counter() < until:
                pass
        return super().command(t_s, q, dq, desired)


class Flipped(LqrPlugin):
    """The LQR with the unactuated axis's feedback (the pendulum's, the ball's) flipped: destabilising."""
    name = "flipped"

    def __init__(self, rig, params):
        super().__init__(rig, self.Params())
        for i, axis in enumerate(rig.axes):
            if not axis.actuated:
                self.gains[:, i] *= -1.0
                self.gains[:, rig.n + i] *= -1.0
        if self.g:
            g = self.g
            self.g = (g[0], g[1], -g[2], -g[3])


class RaisesAfter2s(LqrPlugin):
    name = "raises"

    def __init__(self, rig, params):
        super().__init__(rig, self.Params())

    def command(self, t_s, q, dq, desired):
        if t_s >= 2.0:
            raise RuntimeError("a bug in the student's law")
        return super().command(t_s, q, dq, desired)


class NanAfter1s(RaisesAfter2s):
    name = "nan"

    def command(self, t_s, q, dq, desired):
        return [float("nan")] if t_s >= 1.0 else LqrPlugin.command(self, t_s, q, dq, desired)


class TwiceTheLimit(RaisesAfter2s):
    name = "twice"

    def command(self, t_s, q, dq, desired):
        if t_s >= 1.0:
            return [2.0 * self.rig.inputs[0].limit]
        return LqrPlugin.command(self, t_s, q, dq, desired)


class Leaks(LqrPlugin):
    """Keeps 50 MB more every second (its share each call, written to, so it is resident)."""
    name = "leaks"

    def __init__(self, rig, params):
        super().__init__(rig, self.Params())
        self.hoard = []

    def command(self, t_s, q, dq, desired):
        self.hoard.append(bytearray(b"x" * int(50e6 * self.rig.period_s)))
        return super().command(t_s, q, dq, desired)


class KillsItself(StallsOnce):
    name = "kills"

    def command(self, t_s, q, dq, desired):
        if t_s >= 1.0:
            os._exit(3)
        return LqrPlugin.command(self, t_s, q, dq, desired)
'''
