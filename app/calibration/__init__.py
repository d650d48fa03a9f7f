"""Anchor self-calibration at the edge: anchor-to-anchor ranges in, a proposal out, applied
to the deployment on request (CONTRACT §10). The estimation is ``app.estimation.anchor_calibration``."""
