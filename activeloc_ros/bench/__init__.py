"""Benchmarks: solver scaling, planner comparison, estimator consistency, figures."""
