"""The inverted pendulum carts: the lab cart of Chapter 5 (DAQ volts, (5.26)) and the ideal-force cart of
Chapter 3 (newtons, (3.1)). One model, two inputs; the fast law, observer and simulator kernel that the
cart has always run live next to the generic ones and are tested equal to them."""

from rigs.cart.rig import IdealCartRig, LabCartRig

__all__ = ["IdealCartRig", "LabCartRig"]
