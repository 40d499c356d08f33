"""Capture sessions: the manifest format and ``facerig ingest``."""
__all__: list[str] = []
