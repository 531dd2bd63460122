"""Batch evaluation: eval specs, runs on a local pool or a Dask cluster, evo scores; parameter calibration."""
