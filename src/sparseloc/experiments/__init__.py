"""The paper's experiments: Table I (single images), Table II (the pose graph over a drive), the
calibration, the figures and the report (``sparseloc reproduce`` / ``sparseloc demo``)."""
