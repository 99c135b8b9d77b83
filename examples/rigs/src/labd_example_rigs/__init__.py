"""Example rig plugins for labd (entry-point group ``labd.rigs``)."""
