"""Bundled models, marker maps and example trials (package data)."""
