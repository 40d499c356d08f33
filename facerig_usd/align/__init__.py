"""Part 1a: align the base mesh to every scan (locators, SolveForLocators, LockToScan, RelaxMesh)."""
__all__: list[str] = []
