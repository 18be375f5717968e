"""Benchmark scripts. Run them as modules from the repository root, e.g.
`.venv/bin/python -m benchmarks.ism` (as a file, `benchmarks/acoustics.py` would shadow the
`acoustics` package: then use `PYTHONPATH=. python -P benchmarks/ism.py`)."""
