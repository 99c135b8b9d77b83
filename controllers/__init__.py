"""Control laws, the observer, anti-stiction, baselines and trajectories: pure computation."""
