"""Studying runs: crack metrics, cohesive laws, run folders and figures."""
