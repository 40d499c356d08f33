"""The FaceRig USD schema: where its files live, its version, and its registration with OpenUSD."""
from __future__ import annotations

from pathlib import Path

from facerig_usd import schemas as _schema_resources

__all__ = ["SCHEMA_DIR", "SCHEMA_VERSION", "register"]

SCHEMA_DIR = Path(_schema_resources.__file__).resolve().parent
SCHEMA_VERSION = 1
"""The newest FaceRig schema version this package reads and writes (FaceRigCaptureSessionAPI's schemaVersion)."""

_registered = False


def register() -> None:
    """Register the FaceRig plugin with OpenUSD (idempotent).

    Plug registration is only seen by a schema registry built after it, so this runs when ``facerig_usd`` is
    imported. A process that opened a stage before that import gets a clear error instead of stages whose
    FaceRig prims silently have no schema.
    """
    global _registered
    if _registered:
        return
    from pxr import Plug, Usd

    if not (SCHEMA_DIR / "plugInfo.json").exists():
        return  # only `python -m facerig_usd.schema generate` can run before the files exist
    from pxr import Tf

    try:
        Plug.Registry().RegisterPlugins(str(SCHEMA_DIR))
    except Tf.ErrorException as exc:
        raise ImportError(
            f"{SCHEMA_DIR / 'plugInfo.json'} is broken ({str(exc).strip().splitlines()[-1].strip()}); delete it "
            "and run `python -m facerig_usd.schema generate`") from None
    if Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("FaceRigScanAPI") is None:
        raise ImportError(
            "the FaceRig schema could not be registered: OpenUSD's schema registry was built before "
            "facerig_usd was imported. Import facerig_usd before opening any stage, or set "
            f"PXR_PLUGINPATH_NAME={SCHEMA_DIR}")
    _registered = True
