"""Residual diagnosis of an IMU model against ground truth (``lbdu diagnose``).

Modules: :mod:`.residuals` (preintegration residuals and their input Jacobian),
:mod:`.stats` (mean/trend, whiteness, consistency, spectrum), :mod:`.candidates`
(the open catalogue of effects), :mod:`.regression` (HAC tests, Holm, forward
selection), :mod:`.trace` (the stacked regression), :mod:`.calibration` (the fix
applied to raw IMU), :mod:`.bindings` (a model directory's Linear or learned
inputs), :mod:`.innovations` (the estimators' consistency with vision),
:mod:`.pipeline` (the loop), :mod:`.report` (files).
"""
