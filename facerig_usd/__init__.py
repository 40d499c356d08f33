"""facerig-usd: an actor's facial capture session to a realtime facial rig, with USD as its spine.

Importing the package registers the FaceRig schema with OpenUSD, so import it before opening any stage.
"""
from facerig_usd.errors import FaceRigError
from facerig_usd.schema import register as _register_schema

__all__ = ["FaceRigError", "__version__"]
__version__ = "0.1.0"

_register_schema()
