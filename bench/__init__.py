"""`make bench`: one module per area, each contributing rows to one table."""
