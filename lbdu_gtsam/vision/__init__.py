"""Visual measurements: feature tracks from simulation, real tracks or KLT, and degradation protocols."""
