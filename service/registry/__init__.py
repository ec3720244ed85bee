"""Calibration registry: immutable, numbered, reviewed calibration versions."""
