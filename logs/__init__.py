"""Run logs: the tick record, the MCAP writer (off the hot path), the reader and replay."""
