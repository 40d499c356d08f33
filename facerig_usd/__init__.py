"""facerig-usd: an actor's facial capture session to a realtime facial rig, with USD as its spine.

Importing the package registers the FaceRig schema with OpenUSD, so import it before opening any stage.
"""
from importlib.metadata import PackageNotFoundError, version as _version

from facerig_usd.errors import FaceRigError
from facerig_usd.schema import register as _register_schema

__all__ = ["FaceRigError", "__version__"]
try:
    __version__ = _version("facerig-usd")   # the one version source is pyproject.toml
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

_register_schema()
