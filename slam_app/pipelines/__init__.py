"""Drivers: stream a recording through the core, own the run directory's lifecycle."""
