"""Batch runs: a plan of recordings x configurations, one Ray task per run, one results table."""
