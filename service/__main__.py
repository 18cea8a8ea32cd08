"""``python -m service``: uvicorn with the host, port and workers of ``service.core.config.Settings``
(``PLANNER_HOST``, ``PLANNER_PORT``, ``PLANNER_WORKERS``), like ``planner serve`` (which ``make run`` calls).
uvicorn's own access log is off: the service writes its own (JSON, with request ids)."""

from __future__ import annotations

import uvicorn

from service.core.config import get_settings


def main() -> None:
    s = get_settings()
    uvicorn.run("service.main:app", host=s.host, port=s.port, workers=s.workers, access_log=False)


if __name__ == "__main__":
    main()
