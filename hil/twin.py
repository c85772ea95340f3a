"""Asking the lab twin (:mod:`sim_fallback.lab_sim`) to reset its world before
a hardware trial, when the lab configuration names one (``twin.reset_url``,
loopback only: checked by :class:`hil.lab_config.TwinModel`)."""
from __future__ import annotations

import json
import urllib.error
import urllib.request

from .lab_config import LabConfig

__all__ = ["reset_twin"]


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
