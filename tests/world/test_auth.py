"""The fleet file's router certificate (world/auth.py): kept in the file, admitted by the access control."""

from __future__ import annotations

import json
import stat

import pytest
from cryptography import x509

from voronav.world.auth import AuthError, FleetAuth, router_common_name


def test_the_fleet_file_keeps_the_runs_router_certificate_owner_only(tmp_path):
    auth = FleetAuth.new("cert-run", range(2))
    path = auth.to_file(tmp_path / "fleet.json")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    again = FleetAuth.from_file(path)
    assert again == auth and again.tls is not None
    cert = x509.load_pem_x509_certificate(again.tls["cert"].encode())
    ca = x509.load_pem_x509_certificate(again.tls["ca"].encode())
    cert.verify_directly_issued_by(ca)  # raises if the run's authority did not sign it
    cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
    assert cn == router_common_name("cert-run")
    assert FleetAuth.new("cert-run", range(2)).tls["ca"] != auth.tls["ca"]  # an authority per fleet file


def test_the_routers_role_relays_only_the_runs_keys_and_only_by_certificate(tmp_path):
    acl = FleetAuth.new("cert-run", range(2)).acl()
    subject = next(s for s in acl["subjects"] if s["id"] == "routers")
    assert subject == {"id": "routers", "cert_common_names": ["voronav-router-cert-run"]}
    rules = [r for r in acl["rules"] if r["id"].startswith("routers/")]
    assert {r["flows"][0] for r in rules} == {"ingress", "egress"}
    assert all(r["key_exprs"] == ["voronav/cert-run/**"] for r in rules), rules
    conf = FleetAuth.new("cert-run", range(2)).router_config(tmp_path)
    tls = json.loads(conf["transport/link/tls"])
    assert tls["enable_mtls"] is True and all(stat.S_IMODE((tmp_path / f).stat().st_mode) == 0o600
                                              for f in ("ca.pem", "router.pem", "router-key.pem", "zenoh-users.txt"))
    assert "transport/link/tls" not in FleetAuth.new("cert-run", range(2)).router_config(tmp_path, peering=False)


def test_an_older_fleet_file_without_a_certificate_still_serves_one_router(tmp_path):
    path = FleetAuth.new("old-run", range(2)).to_file(tmp_path / "fleet.json")
    d = json.loads(path.read_text())
    del d["tls"], d["passwords"]["router"]
    path.write_text(json.dumps(d))
    old = FleetAuth.from_file(path)
    assert old.tls is None and "routers" not in {s["id"] for s in old.acl()["subjects"]}
    assert "transport/auth/usrpwd" in old.router_config(tmp_path)
    with pytest.raises(AuthError, match="make a new one with `voronav auth new`"):
        old.require_tls("joining another router")
    d["tls"] = {"ca": "x"}
    path.write_text(json.dumps(d))
    with pytest.raises(AuthError, match="malformed fleet auth file"):
        FleetAuth.from_file(path)
