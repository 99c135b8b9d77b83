"""The lab dashboard: a browser front panel served by ``labd serve`` and the live Foxglove stream.

Everything here sits on top of the REST API (docs/dashboard.md): the page reads the rig's description,
its scope panels and the run kinds' request schemas from the API itself, so a new rig or run kind needs
no new page code. The live data come from the active run's tick ring, read without consuming it.
"""
