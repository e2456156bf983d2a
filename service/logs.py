"""Log set-up for ``roadtrace serve``: plain text, or one JSON object per line (``--log-json``)."""
from __future__ import annotations

import json
import logging
import time


class JsonFormatter(logging.Formatter):
    """``{"time", "level", "logger", "message"}`` plus ``exception`` (one line) when there is one."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


def configure(verbose: bool = False, json_lines: bool = False, stream=None) -> None:
    """The root logger: INFO when verbose (else WARNING), text or JSON lines on stderr."""
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JsonFormatter() if json_lines else
                         logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_roadtrace", False):
            root.removeHandler(h)
    handler._roadtrace = True
    root.addHandler(handler)
    root.setLevel(logging.INFO if verbose else logging.WARNING)
