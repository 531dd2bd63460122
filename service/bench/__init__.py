"""Benchmarks: `fieldloc bench` (matching), bench-landmarks, bench-service, the peers, and the report."""
