"""Rig models: one package per underactuated system (see rigs.base and docs/rigs.md)."""
