"""Exporters of an actor to DCCs and engines (UsdSkel/usdz, glTF, DDS textures, shader source).

Installed as ``facerig_usd.exporters``. Each exporter will be a plain module with the same few functions,
found by name; none is implemented yet (see the project's issues).
"""
__all__: list[str] = []
