"""The backend lifecycle, the registry by name and entry points, and encoder conversion."""

from __future__ import annotations

import math
import sys
import textwrap
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

from hw.base import Backend, Clock, Lifecycle, Sample, StatusFlags
from hw.registry import available_backends, backend_class, open_backend
from labd.config import backend_setup, load_config
from labd.core.errors import BackendNotFoundError, ConfigError, LabError, LifecycleError
from rigs.cart.sensors import EncoderScale


class RecordingBackend(Backend):
    """A complete in-memory backend: it remembers every voltage that reached its output stage."""

    name = "recording"

    def __init__(self, *, period_s: float) -> None:
        super().__init__(period_s=period_s)
        self.outputs: list[float] = []
        self.closed_count = 0
        self._seq = 0

    @property
    def clock(self) -> Clock:
        return Clock.SIMULATED

    @property
    def max_rate_hz(self) -> float:
        return 1000.0

    def _read(self) -> Sample:
        self._seq += 1
        return Sample(self._seq, self._seq, (0, 0), StatusFlags.OK)

    def _write(self, command: Sequence[float]) -> None:
        self.outputs.append(command[0])

    def _close(self) -> None:
        self.closed_count += 1


@pytest.fixture
def backend() -> Iterator[RecordingBackend]:
    b = RecordingBackend.from_setup(backend_setup(load_config()))
    yield b
    b.close()


def test_writes_are_refused_unless_armed(backend: RecordingBackend) -> None:
    assert backend.state is Lifecycle.CONFIGURED
    with pytest.raises(LifecycleError, match="not armed"):
        backend.write(1.0)
    backend.arm()
    backend.write(1.5)
    backend.disarm()
    assert backend.state is Lifecycle.DISARMED
    with pytest.raises(LifecycleError):
        backend.write(2.0)
    assert backend.outputs == [1.5, 0.0], "disarm writes 0 V; refused writes never reach the output"


def test_close_is_idempotent_and_leaves_zero_volts(backend: RecordingBackend) -> None:
    backend.arm()
    backend.write(3.0)
    backend.close()
    backend.close()
    assert backend.outputs[-1] == 0.0
    assert backend.closed_count == 1
    with pytest.raises(LifecycleError):
        backend.read()
    with pytest.raises(LifecycleError):
        backend.arm()


def test_context_manager_leaves_zero_volts_on_an_exception() -> None:
    b = RecordingBackend.from_setup(backend_setup(load_config()))
    with pytest.raises(ZeroDivisionError), b:
        b.arm()
        b.write(4.0)
        raise ZeroDivisionError
    assert b.state is Lifecycle.CLOSED
    assert b.outputs[-1] == 0.0


def test_configure_validates_and_is_refused_while_armed(backend: RecordingBackend) -> None:
    with pytest.raises(ConfigError, match="above what this backend can pace"):
        backend.configure(period_s=1 / 5000)
    with pytest.raises(ConfigError, match="cannot do on-blocks"):
        backend.configure(period_s=1 / 400, on_blocks=True)
    with pytest.raises(ConfigError, match="not > 0"):
        backend.configure(period_s=0.0)
    backend.configure(period_s=1 / 1000)
    assert backend.period_s == pytest.approx(1e-3)
    backend.arm()
    with pytest.raises(LifecycleError, match="while armed"):
        backend.configure(period_s=1 / 400)


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(BackendNotFoundError, match=r"unknown backend 'nope'; available: .*sim") as err:
        backend_class("nope")
    assert isinstance(err.value, LookupError) and isinstance(err.value, LabError)
    with pytest.raises(BackendNotFoundError):
        open_backend("nope", backend_setup(load_config()))


def test_third_party_backend_through_the_entry_point_group(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real distribution on sys.path that registers a backend in ``labd.backends``."""
    (tmp_path / "thirdrig.py").write_text(
        textwrap.dedent(
            """
            from hw.base import Backend, Clock, Sample, StatusFlags

            class ThirdRig(Backend):
                name = "thirdrig"

                @property
                def clock(self):
                    return Clock.HOST

                def _read(self):
                    return Sample(0, 0, (0, 0), StatusFlags.OK)

                def _write(self, command):
                    self.last_volts = command[0]

                def _close(self):
                    pass
            """
        )
    )
    dist = tmp_path / "thirdrig-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdrig\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[labd.backends]\nthirdrig = thirdrig:ThirdRig\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "thirdrig" in available_backends()
    b = open_backend("thirdrig", backend_setup(load_config()))
    assert type(b).__name__ == "ThirdRig"
    b.close()
    (dist / "entry_points.txt").write_text("[labd.backends]\nbroken = thirdrig:Missing\n")
    with pytest.raises(BackendNotFoundError, match="cannot be loaded"):
        backend_class("broken")
    sys.modules.pop("thirdrig", None)


def test_encoder_scale_round_trips_counts() -> None:
    scale = EncoderScale.from_config(load_config().rig.encoders)
    assert scale.cart_position_m(20000) == pytest.approx(1.0)
    assert scale.pendulum_angle_rad(1024) == pytest.approx(math.pi / 2)
    shifted = EncoderScale(20000.0, 4096, cart_zero_counts=100, pendulum_zero_counts=-8)
    assert shifted.cart_position_m(100) == 0.0
    assert shifted.pendulum_angle_rad(-8) == 0.0
