"""Art direction: an edit of the neutral carried onto every expression (deformation transfer), and artists'
fix layers that every rebuild keeps."""
__all__: list[str] = []
