"""Converting a lab file in the old calibration layout (robots as a mapping,
``wheels`` / ``mount``, the object under ``arena.object``) to the layout of
:mod:`hil.lab_config` (``python -m hil.lab_convert convert FILE``)."""
from __future__ import annotations

import shutil
from pathlib import Path

from .lab_config import (LabConfigError, ObjectModel, _read_yaml, load_lab_config, old_layout_problem,
                         parse_lab_config, save_lab_config)


def convert_old_layout(data: dict) -> dict:
    """An old calibration-layout dict (robots as a mapping, ``wheels`` /
    ``mount``, the object under ``arena.object``) in this module's layout."""
    data = dict(data)
    arena = dict(data.get("arena") or {})
    obj = arena.pop("object", None)
    data["arena"] = arena
    if obj and not data.get("objects"):
        o = {k: v for k, v in dict(obj).items() if k in ObjectModel.model_fields}
        data["objects"] = [{"name": "object", **o}]
    robots = data.get("robots")
    if isinstance(robots, dict):
        out = []
        for name, r in robots.items():
            r = dict(r or {})
            port = r.pop("port", None) or r.pop("link", None)
            if not port:
                raise LabConfigError(f"robots.{name}: no port (or link) to convert; add `port: /dev/...` "
                                     "to that entry first")
            e = {"name": str(name), "port": str(port)}
            for k in ("marker_id", "rigid_body", "protocol", "spec"):
                if r.get(k) is not None:
                    e[k] = r[k]
            wheels = dict(r.get("wheels") or r.get("calibration") or {})
            for k in ("fit_rms_position_mm", "fit_rms_heading_deg"):
                if k in r:
                    wheels[k] = r[k]
            if wheels:
                e["calibration"] = {k: v for k, v in wheels.items() if v is not None}
            mount = r.get("mount") or r.get("marker_mount")
            if mount:
                e["marker_mount"] = dict(mount)
            out.append(e)
        data["robots"] = out
    if isinstance(data.get("camera"), dict):
        data["camera"] = {k: v for k, v in data["camera"].items() if v is not None}
    return data


def convert_file(path: str | Path) -> Path:
    """Convert an old-layout file in place; the original is kept as ``FILE.bak``."""
    p = Path(path)
    data = _read_yaml(p)
    if not isinstance(data, dict):
        raise LabConfigError(f"{p}: lab configuration must be a mapping")
    if old_layout_problem(data) is None:
        cfg = parse_lab_config(data)
    else:
        try:
            cfg = parse_lab_config(convert_old_layout(data))
        except LabConfigError as e:
            raise LabConfigError(f"{p}: after conversion: {e}") from None
    bak = p.with_name(p.name + ".bak")
    shutil.copy2(p, bak)
    save_lab_config(cfg, p)
    return bak


def main(argv=None) -> int:
    """``python -m hil.lab_convert check|convert FILE``."""
    import argparse
    import sys
    ap = argparse.ArgumentParser(prog="python -m hil.lab_convert", description="check or convert a lab configuration")
    ap.add_argument("action", choices=["check", "convert"])
    ap.add_argument("file")
    a = ap.parse_args(argv)
    try:
        if a.action == "check":
            cfg = load_lab_config(a.file)
            print(f"{a.file}: valid ({len(cfg.robots)} robots, pose source {cfg.pose_source.kind})")
        else:
            bak = convert_file(a.file)
            print(f"converted {a.file} (the original is {bak})")
    except LabConfigError as e:
        print(f"lab configuration: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
