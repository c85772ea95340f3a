"""Asking the lab twin (:mod:`sim_fallback.lab_sim`) to reset its world before
a hardware trial, when the lab configuration names one (``twin.reset_url``,
loopback only: checked by :class:`hil.lab_config.TwinModel`)."""
from __future__ import annotations

import json
import math
import urllib.error
import urllib.request

from .lab_config import LabConfig

__all__ = ["reset_twin", "wait_reset_seen"]


def reset_twin(cfg: LabConfig) -> dict | None:
    """POST the twin's reset URL; its JSON answer, or None when no twin is
    configured (or resets are switched off).  RuntimeError when it fails."""
    tw = cfg.twin
    if tw is None or not tw.reset_before_trial:
        return None
    req = urllib.request.Request(tw.reset_url, data=b"{}", method="POST",
                                 headers={"Content-Type": "application/json"})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))   # never through a proxy
    try:
        with opener.open(req, timeout=tw.reset_timeout_s) as r:
            body = r.read(65536)
    except (urllib.error.URLError, OSError) as e:
        raise RuntimeError(f"twin.reset_url: the lab twin did not reset ({getattr(e, 'reason', e)})") from None
    try:
        return json.loads(body or b"{}")
    except ValueError:
        return {}


RESET_SEEN_TIMEOUT_S = 5.0    # after a twin reset: how long a trial waits for a frame showing it
RESET_SEEN_TOLERANCE_M = 0.05


def wait_reset_seen(latest, reset: dict, kind: str = "pose",
                    timeout_s: float = RESET_SEEN_TIMEOUT_S, tol_m: float = RESET_SEEN_TOLERANCE_M):
    """After a lab-twin reset, the frame a trial may start from: one whose object
    is within ``tol_m`` of where the twin's answer says it put it.  A frame from
    before the reset (a camera frame rendered before it, a datagram still on its
    way) shows the object where the last trial left it, e.g. at the goal: the
    trial would "deliver" in 0.0 s.  RuntimeError when no such frame comes in
    ``timeout_s``; a twin whose answer gives no object pose is not checked."""
    obj = reset.get("object") if isinstance(reset, dict) else None
    try:
        ox, oy = float(obj[0]), float(obj[1])
    except (TypeError, ValueError, IndexError, KeyError):
        return latest.newest()
    if not (math.isfinite(ox) and math.isfinite(oy)):
        return latest.newest()

    def off(f):
        b = f.bodies.get("object")
        if b is None or not b.valid or not (math.isfinite(b.x) and math.isfinite(b.y)):
            return None
        return math.hypot(b.x - ox, b.y - oy)

    f = latest.wait_for(lambda f: (off(f) is not None and off(f) <= tol_m), timeout_s)
    if f is not None:
        return f
    last = latest.newest()
    d = off(last) if last is not None else None
    where = (f"{d:.2f} m from where the twin put it ({ox:.2f}, {oy:.2f})" if d is not None
             else "no object at all")
    raise RuntimeError(f"the {kind} source still shows {where} {timeout_s:.0f} s after the lab twin reset: "
                       "a pose from before the reset, not starting the trial")
