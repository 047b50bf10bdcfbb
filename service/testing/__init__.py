"""Helpers that start real servers for the tests and the benchmarks (never imported by the service)."""
