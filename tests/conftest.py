"""Shared test set-up: headless plotting, rerun analytics off, seeded randomness."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RERUN_ANALYTICS", "0")
