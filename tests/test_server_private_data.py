"""Bounded, private server data (issue 21 item 11, the parts outside the
server restructure): trial data files 0600 and folders 0700; a token file
that group or others can read is refused with one line; an upload error
never shows a server path; an upload on a full disk is a named storage
error (507), not a bare 500."""
from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from test_server_util import ROOT, Server, free_port, wait_ended
from test_storage_faults import _fill, tmpfs  # noqa: F401  (the tmpfs fixture)

CSV = b"not,a,motive\ncsv,file\n"


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_trial_data_files_are_0600_and_folders_0700(tmp_path):
    data = tmp_path / "data"
    with Server(data) as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 5, "start": True}).json()["id"]
        assert wait_ended(c, tid, 120)["state"] in ("finished", "stopped"), tid
        assert c.post("/recordings", params={"name": "x.csv"}, content=CSV).status_code == 422
        files = [p for p in data.rglob("*") if p.is_file()]
        dirs = [data, *(p for p in data.rglob("*") if p.is_dir())]
        assert any(p.parent.name == str(tid) for p in files), files
        bad = [(str(p.relative_to(tmp_path)), oct(_mode(p))) for p in files if _mode(p) != 0o600]
        bad += [(str(p.relative_to(tmp_path)), oct(_mode(p))) for p in dirs if _mode(p) != 0o700]
        assert not bad, bad


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_a_token_file_group_or_others_may_read_is_refused_in_one_line(tmp_path, mode):
    tok = tmp_path / "token"
    tok.write_text("s3cret-token-value-0123456789\n")
    tok.chmod(mode)
    data = tmp_path / "data"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "serve", "--port", str(free_port()), "--data", str(data),
                        "--token-file", str(tok), "--require-token"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, env={k: v for k, v in os.environ.items() if k not in ("HIL_TOKEN", "HIL_TOKEN_FILE")})
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "readable by group or others" in lines[0] and f"chmod 600 {tok}" in lines[0], lines
    assert "s3cret" not in p.stderr and not data.exists()


def test_a_private_token_file_is_accepted(tmp_path):
    tok = tmp_path / "token"
    tok.write_text("s3cret-token-value-0123456789\n")
    tok.chmod(0o600)
    env = {k: v for k, v in os.environ.items() if k not in ("HIL_TOKEN", "HIL_TOKEN_FILE")}
    srv = Server(tmp_path / "data", extra=("--token-file", str(tok), "--require-token"))
    srv.env = env
    with srv:
        c = srv.client()
        assert c.post("/trials", json={"mode": "fallback"}).status_code == 401
        r = c.post("/trials", json={"mode": "fallback"}, headers={"Authorization": "Bearer s3cret-token-value-0123456789"})
        assert r.status_code == 201, r.text


def test_upload_errors_never_show_a_server_path(tmp_path):
    data = tmp_path / "data"
    with Server(data) as srv:
        c = srv.client()
        for body in (CSV, b"\xff\xfe\x00garbage", b"Format Version,1.23\n" + b"x" * 100):
            r = c.post("/recordings", params={"name": "rec.csv"}, content=body)
            assert r.status_code == 422, r.text
            d = r.json()["detail"]
            assert str(tmp_path) not in d and ".part" not in d and "/" not in d.replace("rec.csv", ""), d
        assert c.post("/recordings", params={"name": "rec.csv"}, content=b"").json()["detail"] == "empty upload"
        assert not [p for p in (data / "uploads").iterdir()]                 # nothing left behind


def test_an_upload_on_a_full_disk_is_a_named_storage_error(tmpfs):  # noqa: F811
    mnt = tmpfs("disk", "size=8m")
    with Server(mnt / "data") as srv:
        c = srv.client()
        filler = _fill(mnt)
        try:
            for path, name in (("/recordings", "big.csv"), ("/calibrations/images", "shot.png")):
                r = c.post(path, params={"name": name}, content=b"x" * (1 << 20))
                print(path, r.status_code, r.text)
                assert r.status_code == 507, r.text
                d = r.json()["detail"]
                assert "storage error: disk full" in d and str(mnt) not in d and ".part" not in d, d
            assert c.get("/api").status_code == 200
        finally:
            filler.unlink()
        leftovers = [p.name for p in (mnt / "data").rglob("*.part")]
        assert not leftovers, leftovers
