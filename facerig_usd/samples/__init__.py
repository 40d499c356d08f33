"""Synthetic capture sessions with ground truth, from a procedural head or the real ICT-FaceKit face."""
__all__: list[str] = []
