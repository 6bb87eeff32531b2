"""Benchmarks: each module exposes `run(quick: bool = False) -> dict` of JSON-able measurements and does
nothing at import; the top-level bench.py collects them."""
