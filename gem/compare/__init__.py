"""Comparing runs stage by stage: tolerances, scene identity, slip events, metrics."""
