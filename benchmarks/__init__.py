"""Benchmarks of aci against a plain NumPy implementation (``python -m benchmarks.run``)."""
