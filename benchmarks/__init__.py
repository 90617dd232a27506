"""Benchmarks of the fast path (``python -m benchmarks``): forward runs, gradients, batches, compile, tuning.

Not tests: nothing here fails on a time. Results go to ``results/benchmarks.{json,md}``.
"""
