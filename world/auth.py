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

A fleet file (``voronav auth new``) holds the run id, its robot ids and every role's password; ``voronav router
--auth FILE`` serves it and ``voronav run --connect ... --auth FILE`` (or a process started by hand with
``--auth``) logs in with it. The orchestrator hands each child only its own credentials, in its environment
(``VORONAV_ZENOH_USER``/``VORONAV_ZENOH_PASSWORD``), never on its command line. Without credentials a process
connects unauthenticated, which only an open router accepts.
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
ROLES = ("world", "service", "orchestrator", "observer")


class AuthError(VoronavError):
    """A fleet file that cannot be read, or that lacks the role asked for."""


def agent_role(robot: int) -> str:
    return f"agent-{int(robot)}"


@dataclass(frozen=True)
class FleetAuth:
    """The credentials of one run's processes (see the module docstring)."""

    run: str
    agents: tuple[int, ...]
    passwords: dict[str, str]  # role (also the Zenoh user name) -> password

    @staticmethod
    def new(run: str, agents) -> FleetAuth:
        ids = tuple(sorted({int(a) for a in agents}))
        roles = [*ROLES, *(agent_role(a) for a in ids)]
        return FleetAuth(check_run_id(run), ids, {r: secrets.token_urlsafe(18) for r in roles})

    # ------------------------------------------------------------------ files
    def to_file(self, path: str | Path) -> Path:
        """Write the fleet file, readable by its owner only."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"format": FORMAT, "run": self.run, "agents": list(self.agents),
                       "passwords": self.passwords}, f, indent=1)
        return path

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
        except (KeyError, TypeError, ValueError) as exc:
            raise AuthError(f"{path}: malformed fleet auth file: {exc}") from None
        return FleetAuth(run, agents, pw)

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

        def role(name: str, ingress: dict[str, list[str]], egress: dict[str, list[str]]) -> None:
            ids = []
            for flow, allowed in (("ingress", ingress), ("egress", egress)):
                for message, key_exprs in allowed.items():
                    rid = f"{name}/{flow}/{message}"
                    rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": [message],
                                  "key_exprs": key_exprs})
                    ids.append(rid)
            subjects.append({"id": name, "usernames": [name]})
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
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}

    def router_config(self, dictionary_file: str | Path) -> dict[str, str]:
        """JSON5 values for a router's config keys: authentication with ``dictionary_file`` (written here,
        owner-only) and the access control."""
        path = Path(dictionary_file)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.dictionary())
        router_pw = secrets.token_urlsafe(18)
        return {"transport/auth/usrpwd": json.dumps({"user": "router", "password": router_pw,
                                                     "dictionary_file": str(path.absolute())}),
                "access_control": json.dumps(self.acl())}


def credentials_from_env() -> tuple[str, str] | None:
    """The (user, password) this process was given by its orchestrator, if any."""
    user, pw = os.environ.get(USER_ENV), os.environ.get(PASSWORD_ENV)
    return (user, pw) if user and pw else None
