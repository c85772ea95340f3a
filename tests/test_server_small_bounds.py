"""Issue 21 item 11 (rest): an uploads quota (files and bytes, set on the
command line) answered 507 with a message; the page cannot be framed; one
clock read per access-log line (real uvicorn server)."""
from __future__ import annotations

import re
from datetime import datetime

from test_server_util import Server


def test_uploads_quota_files_and_bytes_is_507_with_a_message(tmp_path):
    extra = ("--uploads-max-files", "3", "--uploads-max-bytes", "5000")
    with Server(tmp_path / "data", extra=extra) as srv:
        c = srv.client()
        for i in range(3):
            r = c.post("/calibrations/images", params={"name": f"b{i}.png"}, content=b"x" * 100)
            assert r.status_code == 201, r.text
        r = c.post("/calibrations/images", params={"name": "b3.png"}, content=b"x" * 100)
        assert r.status_code == 507, r.text
        d = r.json()["detail"]
        assert "quota" in d and "3 files" in d and "--uploads-max-files" in d and str(tmp_path) not in d, d
        # replacing an upload of the same name is not a new file
        assert c.post("/calibrations/images", params={"name": "b0.png"}, content=b"y" * 100).status_code == 201
        # bytes: a body that would pass the byte quota is refused, and leaves nothing behind
        r = c.post("/calibrations/images", params={"name": "b1.png"}, content=b"z" * 6000)
        assert r.status_code == 507 and "bytes" in r.json()["detail"], r.text
        files = sorted(p.name for p in (tmp_path / "data").rglob("*") if p.is_file() and "b" in p.name[:2])
        assert files == ["b0.png", "b1.png", "b2.png"], files


def test_the_status_page_cannot_be_framed(tmp_path):
    with Server(tmp_path / "data") as srv:
        for path in ("/", "/api"):
            r = srv.client().get(path)
            assert r.status_code == 200
            assert r.headers.get("x-frame-options") == "DENY", r.headers
            assert "frame-ancestors 'none'" in r.headers.get("content-security-policy", ""), r.headers


def test_access_log_timestamps_never_run_backwards(tmp_path, monkeypatch):
    """Seconds and milliseconds of a line come from one clock reading: with a
    clock that steps at each read (x.999 then x+1.000) the old two reads wrote x.000."""
    import time as _time

    from hil.server_guard import AccessLog
    reads = iter([1000.9995, 1001.0004, 1001.0005, 1001.0006])
    monkeypatch.setattr(_time, "time", lambda: next(reads))
    log = AccessLog(tmp_path / "access.log")
    log.write(("127.0.0.1", 1), "POST", "/estop", 200, "none", None)
    log.write(("127.0.0.1", 1), "POST", "/estop", 200, "none", None)
    log.close()
    stamps = [re.match(r"(\S+)Z ", ln).group(1) for ln in (tmp_path / "access.log").read_text().splitlines()]
    ts = [datetime.strptime(s, "%Y-%m-%dT%H:%M:%S.%f").timestamp() for s in stamps]
    assert ts == sorted(ts), stamps
