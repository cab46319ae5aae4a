"""Experiments: the staged reproduction (profiles, pipeline, cache, raw results, films,
calibration), the evidence, claims and release (imports every layer below)."""
