"""The OpenAPI document says what the server does: auth declared, every error
documented with the body really sent; schemathesis ``--checks all`` against a
real server (token required, bounded, seeded) finds nothing."""
from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from test_server_util import ROOT, Server

TOKEN = "tok-schema-3d9a"
# Failures tolerated here (none: every request model refuses every
# schema-violating value, e.g. ``false`` for a number).
KNOWN_ELSEWHERE: set = set()


def test_openapi_declares_auth_and_documents_errors(tmp_path):
    from hil.grf_server import ServerSettings, create_app
    doc = create_app(ServerSettings(data_dir=tmp_path, require_token=True, token=TOKEN)).openapi()
    schemes = doc["components"]["securitySchemes"]
    assert schemes["bearer"] == {"type": "http", "scheme": "bearer", "description": schemes["bearer"]["description"]}
    assert schemes["hilToken"]["in"] == "header" and schemes["hilToken"]["name"] == "X-HIL-Token"
    paths = doc["paths"]
    for path, method in (("/trials", "post"), ("/config", "put"), ("/trials/{trial_id}/start", "post"),
                         ("/recordings", "post"), ("/calibrations", "post")):
        op = paths[path][method]
        assert op["security"] == [{"bearer": []}, {"hilToken": []}], path
        assert "401" in op["responses"], path
    for path in ("/estop", "/trials/{trial_id}/stop"):           # never need a token
        assert "security" not in paths[path]["post"] and "401" not in paths[path]["post"]["responses"]
        assert not {"411", "413"} & set(paths[path]["post"]["responses"])
    err = {"$ref": "#/components/schemas/Error"}
    assert paths["/trials/{trial_id}"]["get"]["responses"]["404"]["content"]["application/json"]["schema"] == err
    assert paths["/trials/{trial_id}/start"]["post"]["responses"]["409"]["content"]["application/json"]["schema"] == err
    assert paths["/trials"]["post"]["responses"]["422"]["content"]["application/json"]["schema"] == err
    assert "HTTPValidationError" not in doc["components"]["schemas"]


def test_schemathesis_all_checks_find_nothing(tmp_path):
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe is None:
        pytest.skip("schemathesis CLI not installed (pip install -e '.[test]')")
    with Server(tmp_path / "data", env={"HIL_TOKEN": TOKEN}, extra=["--require-token"]) as srv:
        cmd = [exe, "--config-file", str(ROOT / "tests" / "schemathesis.toml"), "run", f"{srv.url}/openapi.json",
               "--checks", "all", "--max-examples", "5", "--seed", "1", "--generation-deterministic",
               "--request-timeout", "10",
               "-H", f"Authorization: Bearer {TOKEN}"]
        p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=180)
        out = p.stdout + p.stderr
        c = srv.client()
        assert c.get("/api").status_code == 200                # still healthy afterwards
        for t in c.get("/trials", params={"limit": 1000}).json():
            if t["state"] in ("starting", "running"):
                c.post(f"/trials/{t['id']}/stop")
    found, op = set(), None
    for line in out.splitlines():
        m = re.match(r"^_{3,} (\S+ \S+) _{3,}$", line)
        if m:
            op = m.group(1)
        m = re.match(r"^- (ST\d+) ", line)
        if m and op:
            found.add((op, m.group(1)))
    print(out[-4000:])
    assert "Test cases:" in out, out[-3000:]
    assert not (found - KNOWN_ELSEWHERE), sorted(found)
    assert p.returncode == 0 or found, out[-3000:]            # a non-zero exit always names its failures


def test_every_operation_answers_401_without_a_token_exactly_when_documented(tmp_path):
    """Each documented operation, sent without a token to a server that requires
    one: it answers 401 exactly when its OpenAPI entry lists 401 and a security
    requirement (the oracle is the server's answer, not the route table the
    document is built from; ``/calibrations/{job_id}/cancel`` once needed the
    token without saying so)."""
    import httpx
    with Server(tmp_path / "data", env={"HIL_TOKEN": TOKEN}, extra=["--require-token"]) as srv:
        doc = httpx.get(srv.url + "/openapi.json").json()
        wrong = []
        for path, item in doc["paths"].items():
            url = srv.url + re.sub(r"\{[^}]+\}", "1", path)
            for method, op in item.items():
                r = httpx.request(method.upper(), url, json={}, timeout=10)
                says = "401" in op["responses"] and bool(op.get("security"))
                if (r.status_code == 401) != says:
                    wrong.append(f"{method.upper()} {path}: answered {r.status_code}, document lists 401: {says}")
        assert not wrong, wrong
