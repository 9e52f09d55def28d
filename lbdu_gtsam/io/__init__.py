"""Readers and writers for datasets, bags and trajectory files."""
