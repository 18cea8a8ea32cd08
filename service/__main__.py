"""``python -m service``: uvicorn with the host, port and workers of ``service.core.config.Settings``
(``PLANNER_HOST``, ``PLANNER_PORT``, ``PLANNER_WORKERS``); ``make run`` calls uvicorn directly."""

from __future__ import annotations

import uvicorn

from service.core.config import get_settings


def main() -> None:
    s = get_settings()
    uvicorn.run("service.main:app", host=s.host, port=s.port, workers=s.workers)


if __name__ == "__main__":
    main()
