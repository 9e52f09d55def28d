"""Factor-graph estimators on the learned IMU models: the fixed-lag iSAM2
smoother (:mod:`.fixed_lag`) and offline batch refinement (:mod:`.batch`)."""
