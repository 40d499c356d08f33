"""Validation of actor stages: OpenUSD's registered validators plus the FaceRig rules (``faceRig:*``)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from pxr import Usd, UsdValidation

from facerig_usd.errors import FaceRigError
from facerig_usd.validators.rules import KEYWORD, RULES, register_rules

__all__ = ["Finding", "validate_stage", "validate_with", "validator_names", "USDZ_VALIDATORS", "RULES", "KEYWORD"]

_SEVERITY = {
    UsdValidation.ValidationErrorType.Error: "error",
    UsdValidation.ValidationErrorType.Warn: "warning",
    UsdValidation.ValidationErrorType.Info: "info",
}


@dataclass(frozen=True)
class Finding:
    """One validation finding, as printed by ``facerig validate`` (and as its ``--json`` objects)."""

    id: str
    severity: str
    path: str
    message: str

    def as_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        return f"{self.severity.upper():7} {self.id}  {self.path}  {self.message}"


def _finding(error: UsdValidation.ValidationError) -> Finding:
    sites = error.GetSites()
    paths = []
    for site in sites:
        if site.IsPrim() or site.IsProperty():
            paths.append(str(site.GetPrim().GetPath() if site.IsPrim() else site.GetProperty().GetPath()))
        elif site.GetLayer():
            paths.append(site.GetLayer().identifier)
    path = ", ".join(paths) or "/"
    identifier = error.GetIdentifier() or error.GetName()
    return Finding(identifier, _SEVERITY.get(error.GetType(), "info"), path, error.GetMessage().strip())


def validate_stage(stage: Usd.Stage, *, only_facerig: bool = False) -> list[Finding]:
    """Run every registered validator (OpenUSD's and FaceRig's) on ``stage``; findings sorted by path and id."""
    register_rules()
    registry = UsdValidation.ValidationRegistry()
    if only_facerig:
        validators = registry.GetOrLoadValidatorsByName([f"{KEYWORD}:{rule.name}" for rule in RULES])
    else:
        validators = registry.GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    findings = {_finding(e) for e in errors if not e.HasNoError()}
    return sorted((f for f in findings if not _udim_blind(f)), key=lambda f: (f.path, f.id, f.message))


_UDIM_BLIND = {"usdShadeValidators:NormalMapTextureValidator.InvalidFile"}


def _udim_blind(finding: Finding) -> bool:
    """OpenUSD's normal-map validator (usd-core 26.11) resolves ``inputs:file`` as one file and calls a ``<UDIM>``
    template unresolvable; the FaceRig TextureExists and MapSet rules check each of its tiles instead."""
    return finding.id in _UDIM_BLIND and "<UDIM>" in finding.message


USDZ_VALIDATORS = ("usdUtilsValidators:RootPackageValidator", "usdUtilsValidators:FileExtensionValidator",
                   "usdUtilsValidators:UsdzPackageValidator", "usdUtilsValidators:PackageEncapsulationValidator")
"""OpenUSD's validators of the keyword ``UsdzValidators``, by name."""


def validator_names(keyword: str) -> list[str]:
    """The names of OpenUSD's registered validators that carry ``keyword`` (``UsdSkelValidators``, ...)."""
    registry = UsdValidation.ValidationRegistry()
    return sorted(m.name for m in registry.GetValidatorMetadataForKeyword(keyword))


def validate_with(stage: Usd.Stage, names: list[str] | tuple[str, ...]) -> list[Finding]:
    """Run the named OpenUSD validators (``GetOrLoadValidatorsByName``) on ``stage``; findings sorted."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadValidatorsByName(list(names))
    if len(validators) != len(names):
        found = {v.GetMetadata().name for v in validators}
        raise FaceRigError(f"no OpenUSD validator named {', '.join(n for n in names if n not in found)}")
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return sorted({_finding(e) for e in errors if not e.HasNoError()}, key=lambda f: (f.path, f.id, f.message))
