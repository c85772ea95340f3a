"""The GRF server's routes, one ``APIRouter`` per resource (``hil.grf_server``
is the app that includes them).  Handlers reach the server's parts through
the FastAPI dependencies of :mod:`hil.routes.deps`; none holds state of its own."""
from __future__ import annotations

from . import calibrations, campaigns, config, estop, info, live, recordings, robots, trials

ROUTERS = (info.router, config.router, robots.router, calibrations.router, trials.router, estop.router,
           recordings.router, live.router, campaigns.router)
