"""Missions: the typed model, YAML I/O and validation, presets, generated scenarios."""
