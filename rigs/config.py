"""The ``[rig]`` section: which rig model a config selects, and that rig's own blocks.

Each rig validates its blocks with the models it declares (``rigs.base.RigModel``); the carts' are in
``rigs/cart/config.py``, the ball and beam's in ``rigs/ball_beam/config.py``.
"""

from __future__ import annotations

from typing import Any

from labd.core.section import Section, q


class RigConfig(Section):
    """What the controllers and the loop believe about the rig: which rig model, and its own blocks.

    ``plant``, the sensors block (``encoders`` for the carts, ``sensors`` for other rigs) and ``limits``
    are validated by the models the rig declares (see ``rigs.base.RigModel``); a block the rig does
    not have is an error.
    """

    model: str = q("lab-cart", "rig model name (see `labd rigs`)")
    plant: Any = None
    encoders: Any = None
    sensors: Any = None
    limits: Any = None
