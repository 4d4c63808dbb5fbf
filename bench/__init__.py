"""Benchmarks: tables of time against error, run by `python -m bench` (make bench).

Each module bench/<name>.py exposes `run(quick: bool = False) -> list[dict]`, one
dict per table row (plain numbers and strings). `python -m bench` discovers them,
prints one table per module and writes every row to bench/results.json.
"""
