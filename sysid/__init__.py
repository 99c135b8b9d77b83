"""System identification: step tests on blocks, friction tests, fits and parameter sets."""
