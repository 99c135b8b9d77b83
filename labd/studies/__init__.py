"""Studies: sweeps of config overrides and tuning of the controller constants, each trial a whole
simulated run (the body of ``labd run trajectory``), spread over a Dask cluster (docs/sweeps.md)."""
