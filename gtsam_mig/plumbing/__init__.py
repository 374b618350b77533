"""Plumbing every layer may use: the exception hierarchy, input checks, progress callbacks,
strict JSON parsing, the optional compiled loops and the Dask runner.

Nothing here knows about sensors, observations or estimators.
"""
