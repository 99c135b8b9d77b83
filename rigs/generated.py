"""Config models generated from a rig's axes and sensors (``[sim.initial]``, ``[sim.encoders]``).

They are made on first use; this module finds them by name, so a config holding one pickles into a
spawned process (the loop's) like any other.
"""

from typing import Any


def __getattr__(name: str) -> Any:
    from rigs.base import generated_model

    if "__" not in name or name.startswith("__"):
        raise AttributeError(name)
    return generated_model(name)
