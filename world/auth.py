"""An authenticated, authorized bus for one run, with Zenoh's own mechanisms.

Every process of a run logs in to the router with a user and password of its own (Zenoh's ``usrpwd``
authentication; the router holds the dictionary), generated per run. The router's access control then allows each
user exactly what its role needs, on the run's keys only, and denies everything else (``default_permission:
deny``):

* ``agent-<i>`` publishes only its own step key and declares only its own liveliness token; it receives its own
  ticks, the beacon cells, the result and the world's liveliness, and queries the scenario;
* ``world`` alone publishes ticks, cells, progress and the result, and alone queries the reservation service (it
  relays the requests that came on the authenticated step keys, so a request's robot is the key it came on);
* ``service`` alone answers reservation queries;
* ``orchestrator`` watches the result, the progress and the agents' liveliness; ``observer`` may read everything
  (subscribe, corridor states, scenario) and write nothing.

A fleet file (``voronav auth new``) holds the run id, its robot ids, every role's password and the run's router
certificate; ``voronav router --auth FILE`` serves it and ``voronav run --connect ... --auth FILE`` (or a process
started by hand with ``--auth``) logs in with it. The orchestrator hands each child only its own credentials, in
its environment (``VORONAV_ZENOH_USER``/``VORONAV_ZENOH_PASSWORD``), never on its command line. Without
credentials a process connects unauthenticated, which only an open router accepts.

**Routers that check logins admit each other by certificate.** A router of one machine joins another's over a
``tls/`` link with mutual TLS: both ends show the run's router certificate, signed by a certificate authority made
for the run alone (its key is discarded once the certificate is signed), and each end's access control lets a link
whose certificate names the run's routers (``cert_common_names``) relay the run's keys, and nothing else. A Zenoh
login (``usrpwd``) is checked only by the end that accepts a link, so it cannot tell the joining router who it
joined; a certificate is checked by both. Each router still checks its own machine's processes by their logins, so
a robot on machine B may publish only its own step key, wherever the message is delivered: the routers trust each
other's checks, and nobody without the fleet file can be a router of the run.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from voronav.world.errors import VoronavError
from voronav.world.keys import Keys, check_run_id

USER_ENV = "VORONAV_ZENOH_USER"
PASSWORD_ENV = "VORONAV_ZENOH_PASSWORD"
FORMAT = "voronav-fleet-auth/1"
ROLES = ("world", "service", "orchestrator", "observer", "router")  # "router": a joining router's login
# every kind of message a link may carry, for the routers' relay rules
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
CERT_DAYS = 400


class AuthError(VoronavError):
    """A fleet file that cannot be read, or that lacks the role asked for."""


def agent_role(robot: int) -> str:
    return f"agent-{int(robot)}"


def router_common_name(run: str) -> str:
    """The common name of a run's router certificate, which the routers' access control admits."""
    return f"voronav-router-{run}"


def make_router_tls(run: str) -> dict[str, str]:
    """A certificate authority for ``run`` alone and one router certificate it signs (EC P-256, PEM): the ``ca``
    certificate, the router's ``cert`` and its ``key``. The authority's key is not kept: no other certificate
    can be made for the run."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(hours=1), now + datetime.timedelta(days=CERT_DAYS)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"voronav fleet CA of run {run}")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    cn = router_common_name(run)
    cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM
    return {"ca": ca.public_bytes(pem).decode(), "cert": cert.public_bytes(pem).decode(),
            "key": key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()).decode()}


@dataclass(frozen=True)
class FleetAuth:
    """The credentials of one run's processes (see the module docstring)."""

    run: str
    agents: tuple[int, ...]
    passwords: dict[str, str]  # role (also the Zenoh user name) -> password
    tls: dict[str, str] | None = None  # the run's router certificate (make_router_tls); None in older files

    @staticmethod
    def new(run: str, agents, *, routers: bool = True) -> FleetAuth:
        """Fresh credentials for ``run``; with ``routers`` also the run's router certificate (a fleet file for
        several machines; an embedded router that no other router joins needs none)."""
        ids = tuple(sorted({int(a) for a in agents}))
        roles = [*ROLES, *(agent_role(a) for a in ids)]
        run = check_run_id(run)
        return FleetAuth(run, ids, {r: secrets.token_urlsafe(18) for r in roles},
                         make_router_tls(run) if routers else None)

    # ------------------------------------------------------------------ files
    def to_file(self, path: str | Path) -> Path:
        """Write the fleet file, readable by its owner only."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return _write_private(path, json.dumps({"format": FORMAT, "run": self.run, "agents": list(self.agents),
                                                "passwords": self.passwords,
                                                **({"tls": self.tls} if self.tls else {})}, indent=1))

    @staticmethod
    def from_file(path: str | Path) -> FleetAuth:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise AuthError(f"{path}: cannot read the fleet auth file: {exc}") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise AuthError(f"{path}: not a voronav fleet auth file (expected format {FORMAT!r}; "
                            f"make one with `voronav auth new`)")
        try:
            agents = tuple(int(a) for a in d["agents"])
            pw = {str(k): str(v) for k, v in dict(d["passwords"]).items()}
            run = check_run_id(str(d["run"]))
            tls = d.get("tls")
            if tls is not None:
                tls = {part: str(tls[part]) for part in ("ca", "cert", "key")}
        except (KeyError, TypeError, ValueError) as exc:
            raise AuthError(f"{path}: malformed fleet auth file: {exc}") from None
        return FleetAuth(run, agents, pw, tls)

    def credentials(self, role: str) -> tuple[str, str]:
        if role not in self.passwords:
            raise AuthError(f"the fleet auth file of run {self.run} has no credentials for {role!r}")
        return role, self.passwords[role]

    def env(self, role: str) -> dict[str, str]:
        """The environment that gives a child process ``role``'s credentials."""
        user, pw = self.credentials(role)
        return {USER_ENV: user, PASSWORD_ENV: pw}

    def dictionary(self) -> str:
        """The router's user:password dictionary."""
        return "".join(f"{user}:{pw}\n" for user, pw in sorted(self.passwords.items()))

    # ------------------------------------------------------------------ access control
    def acl(self) -> dict:
        """The router's ``access_control`` section for this run."""
        k = Keys(self.run)
        r = k.root
        rules: list[dict] = []
        policies: list[dict] = []
        subjects: list[dict] = []

        def role(name: str, ingress: dict[str, list[str]], egress: dict[str, list[str]],
                 subject: dict | None = None) -> None:
            ids = []
            for flow, allowed in (("ingress", ingress), ("egress", egress)):
                for message, key_exprs in allowed.items():
                    rid = f"{name}/{flow}/{message}"
                    rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": [message],
                                  "key_exprs": key_exprs})
                    ids.append(rid)
            subjects.append({"id": name, **(subject or {"usernames": [name]})})
            policies.append({"rules": ids, "subjects": [name]})

        for a in self.agents:
            role(agent_role(a),
                 {"put": [k.step(a)], "liveliness_token": [k.alive_agent(a)],
                  "declare_subscriber": [k.tick(a), f"{r}/cell/**", k.result],
                  "declare_liveliness_subscriber": [k.alive_world], "query": [k.scenario]},
                 {"put": [k.tick(a), f"{r}/cell/**", k.result], "liveliness_token": [k.alive_world],
                  "reply": [k.scenario], "declare_subscriber": [k.step(a), k.all_steps]})
        role("world",
             {"put": [f"{r}/cell/**", f"{r}/agent/*/tick", k.progress, k.result],
              "declare_subscriber": [k.all_steps], "declare_queryable": [k.scenario], "reply": [k.scenario],
              "declare_liveliness_subscriber": [k.alive_agents, k.alive_service],
              "liveliness_token": [k.alive_world], "query": [k.reservation]},
             {"put": [k.all_steps], "query": [k.scenario], "reply": [k.reservation],
              "liveliness_token": [k.alive_agents, k.alive_service], "declare_queryable": [k.reservation],
              "declare_subscriber": [f"{r}/cell/**", f"{r}/agent/*/tick", k.progress, k.result]})
        role("service",
             {"declare_queryable": [k.reservation, k.all_corridors], "reply": [f"{r}/reservation/**"],
              "declare_subscriber": [k.result, k.progress],
              "declare_liveliness_subscriber": [k.alive_agents, k.alive_world],
              "liveliness_token": [k.alive_service], "query": [k.scenario]},
             {"query": [f"{r}/reservation/**"], "put": [k.result, k.progress], "reply": [k.scenario],
              "liveliness_token": [k.alive_agents, k.alive_world], "declare_queryable": [k.scenario]})
        role("orchestrator",
             {"declare_subscriber": [k.result, k.progress], "declare_liveliness_subscriber": [k.alive_agents]},
             {"put": [k.result, k.progress], "liveliness_token": [k.alive_agents]})
        role("observer",
             {"declare_subscriber": [f"{r}/**"], "query": [f"{r}/reservation/corridor/**", k.scenario],
              "declare_liveliness_subscriber": [f"{r}/alive/**"], "liveliness_query": [f"{r}/alive/**"]},
             {"put": [f"{r}/**"], "reply": [f"{r}/reservation/corridor/**", k.scenario],
              "liveliness_token": [f"{r}/alive/**"]})
        if self.tls is not None:  # another machine's router: relays the run's keys both ways, by its certificate
            relay = {m: [f"{r}/**"] for m in ALL_MESSAGES}
            role("routers", relay, relay, {"cert_common_names": [router_common_name(self.run)]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}

    def router_config(self, folder: str | Path, *, peering: bool = True) -> dict[str, str]:
        """JSON5 values for a router's config keys: authentication with a dictionary, with ``peering`` the run's
        router certificate for ``tls/`` links to other routers (mutual TLS), and the access control. The
        dictionary (``zenoh-users.txt``) and the certificate files are written into ``folder``, owner-only."""
        folder = Path(folder).absolute()

        def secret(name: str, text: str) -> str:
            return str(_write_private(folder / name, text))

        # the login it joins another router with (an older file has none: that router cannot join another)
        pw = self.passwords.get("router") or secrets.token_urlsafe(18)
        conf = {"transport/auth/usrpwd": json.dumps({"user": "router", "password": pw,
                                                     "dictionary_file": secret("zenoh-users.txt", self.dictionary())}),
                "access_control": json.dumps(self.acl())}
        if peering and self.tls is not None:
            cert, key = secret("router.pem", self.tls["cert"]), secret("router-key.pem", self.tls["key"])
            conf["transport/link/tls"] = json.dumps({
                "root_ca_certificate": secret("ca.pem", self.tls["ca"]), "enable_mtls": True,
                "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key,
                # a router is known by its certificate's name, not by an address: the routers' machines may be
                # reached by any address
                "verify_name_on_connect": False})
        return conf

    def require_tls(self, why: str) -> None:
        """Raise, naming ``why``, when this fleet file holds no router certificate (made by an older voronav)."""
        if self.tls is None:
            raise AuthError(f"{why} needs the run's router certificate, and this fleet file (run {self.run}) has "
                            f"none: an older voronav made it; make a new one with `voronav auth new`")


def _write_private(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``, readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def credentials_from_env() -> tuple[str, str] | None:
    """The (user, password) this process was given by its orchestrator, if any."""
    user, pw = os.environ.get(USER_ENV), os.environ.get(PASSWORD_ENV)
    return (user, pw) if user and pw else None
