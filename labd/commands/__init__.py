"""Sub-commands of the ``labd`` CLI."""
