"""Experiment scripts: each declares a config and calls helijax; no maths lives here."""
