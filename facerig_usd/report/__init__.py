"""``report/index.html`` in an actor: a static page (no server, no script) of what the pipeline made, to look at."""
from facerig_usd.report.page import write_report

__all__ = ["write_report"]
