"""One router per resource: runs, safety (e-stop/reset), rig (rig/health/metrics), live stream."""
