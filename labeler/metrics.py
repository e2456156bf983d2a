"""Method step 14 (the scores): defined once in ``roadtrace.core.metrics``, re-exported here."""
from roadtrace.core.metrics import Confusion, MetricsError, confusion, scores, total_confusion  # noqa: F401
