"""Fitted confidence models (written by benchmarks/calibrate_confidence.py; do not edit by hand)."""

# Placeholder until the first fit: a model on the inlier count alone.
MODELS = {
    "version": "0",
    "fitted_on": "placeholder",
    "target": "within (2 m, 5 deg)",
    "models": [
        {"features": ["log_inliers"], "coef": [1.0], "intercept": 0.0, "mean": [4.0], "scale": [1.0]},
    ],
}
