"""Hardware I/O: one backend interface, a registry by name, the simulator and the CAN/serial DAQ."""

from hw.base import Backend, Clock, Lifecycle, Sample, StatusFlags
from hw.registry import available_backends, backend_class, open_backend

__all__ = [
    "Backend",
    "Clock",
    "Lifecycle",
    "Sample",
    "StatusFlags",
    "available_backends",
    "backend_class",
    "open_backend",
]
