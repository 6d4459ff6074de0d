"""Ingest: the file registry of a scene's raw videos (read-only inputs)."""
