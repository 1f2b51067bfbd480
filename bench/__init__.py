"""Benchmarks (``make bench``): numbers printed and saved, never asserted in tests."""
