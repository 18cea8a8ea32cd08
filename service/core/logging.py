"""Log lines an operator can read and a log shipper can parse: one JSON object per line (or plain text,
``PLANNER_LOG_FORMAT=text``), each carrying the request id of the request it belongs to.

The request id lives in a context variable set by ``service.api.middleware.RequestContextMiddleware``;
route handlers run in a thread pool that copies the context, so a line logged anywhere while a request is
handled (an internal error's traceback included) names it. Lines outside a request have ``request_id``
null. Extra structured fields go in ``extra={"fields": {...}}``.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import sys

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)
LOGGER_NAMES = ("service", "service.access")
UVICORN_LOGGERS = ("uvicorn.error",)     # its start-up and error lines, in the same format (its level kept)


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
               "level": record.levelname.lower(), "logger": record.name,
               "request_id": getattr(record, "request_id", None), "message": record.getMessage()}
        out.update(getattr(record, "fields", None) or {})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        rid = getattr(record, "request_id", None)
        fields = getattr(record, "fields", None) or {}
        extra = " ".join(f"{k}={v}" for k, v in fields.items())
        line = (f"{self.formatTime(record)} {record.levelname} {record.name}"
                f"{f' [{rid}]' if rid else ''}: {record.getMessage()}{f' {extra}' if extra else ''}")
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def configure_logging(log_format: str = "json") -> None:
    """One stderr handler per service logger, set once per process (re-configuring replaces it)."""
    formatter: logging.Formatter = JsonFormatter() if log_format == "json" else TextFormatter()
    for name in (*LOGGER_NAMES, *UVICORN_LOGGERS):
        log = logging.getLogger(name)
        for h in list(log.handlers):
            if getattr(h, "_planner", False):
                log.removeHandler(h)
        handler = logging.StreamHandler(sys.stderr)
        handler._planner = True          # type: ignore[attr-defined]
        handler.setFormatter(formatter)
        handler.addFilter(RequestIdFilter())
        log.addHandler(handler)
        if name in LOGGER_NAMES:
            log.setLevel(logging.INFO)
        log.propagate = False
