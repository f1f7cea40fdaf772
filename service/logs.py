"""Structured logging: one JSON object per line (or plain text), request id included.

Only the service's loggers (``equigspr.*``) and uvicorn's are configured, not the root
logger, so importing the app inside another program (or pytest) leaves its logging alone.
Extra fields passed with ``extra={...}`` become keys of the JSON line.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any

__all__ = ["configure_logging", "JsonFormatter", "access_log"]

_STD = set(vars(logging.LogRecord("x", 0, "x", 0, "x", None, None))) | {
    "message",
    "asctime",
    "taskName",
    "color_message",
}
access_log = logging.getLogger("equigspr.access")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STD and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, separators=(",", ":"))


class TextFormatter(logging.Formatter):
    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        base = super().format(record)
        extra = {k: v for k, v in vars(record).items() if k not in _STD and not k.startswith("_")}
        return base + ("".join(f" {k}={v}" for k, v in extra.items()) if extra else "")


_HANDLER_TAG = "_equigspr_handler"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (so pytest's capture sees it)."""

    @property  # type: ignore[override]
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def configure_logging(fmt: str = "json", level: str = "INFO", stream=None) -> None:
    """Install one handler on the ``equigspr`` and ``uvicorn`` loggers (idempotent)."""
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    setattr(handler, _HANDLER_TAG, True)
    for name in ("equigspr", "uvicorn", "uvicorn.error"):
        logger = logging.getLogger(name)
        for h in list(logger.handlers):
            if getattr(h, _HANDLER_TAG, False):
                logger.removeHandler(h)
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False
    # uvicorn.error propagates into uvicorn by default: keep one copy of each line
    logging.getLogger("uvicorn.error").handlers = [
        h for h in logging.getLogger("uvicorn.error").handlers if not getattr(h, _HANDLER_TAG, False)
    ]
    logging.getLogger("uvicorn.error").propagate = True
