"""The benchmarks behind `crossmaps bench`: each returns one JSON-able dict with its figures and
`machine_probe_ms` (`probe.py`). Services never import from here."""
