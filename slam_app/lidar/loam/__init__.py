"""LOAM-style feature registration: ring features, scan-to-map edge / plane residuals."""
