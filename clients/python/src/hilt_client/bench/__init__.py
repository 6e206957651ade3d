"""Benchmarks run from Python against a hilt server (``python -m hilt_client.bench.pointmaze``)."""
