"""Which code made a result: the package version, the git commit (with a dirty flag and a digest of the
uncommitted changes when run from a checkout) and a digest of everything that shapes a run's result.

A sweep row and a run's recording carry both (``tools/sweep.py``, ``world/recording.py``), so a table made in
parts while the code changed says so, and resuming it with other code refuses to mix (unless asked to).

- :func:`code_version` — ``{"version", "commit", "dirty"}`` of the running package, and :func:`code_id` the
  one string that names it: ``0.1.0+g1a2b3c4d5e6f`` from a clean checkout, ``0.1.0+g1a2b3c4d5e6f.dirty.9f8e7d6c``
  from one with uncommitted changes (a digest of ``git diff HEAD`` and of untracked Python files: two different
  dirty trees differ),
  ``0.1.0`` from an installed wheel (no git).
- :func:`run_digest` — a short hex digest of the resolved scenario (map, robots, channel, seed, time limit,
  planner), the variant and the agent's parameters: two runs with the same digest and code id give the same
  result (lockstep runs are deterministic).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

PACKAGE_DIR = Path(__file__).resolve().parent.parent  # the voronav package (a checkout's root when editable)


@functools.cache
def code_version() -> dict[str, Any]:
    """The running code: ``version`` (the package's), ``commit`` (git HEAD, "" outside a checkout), ``dirty``
    (tracked files changed since it; None outside a checkout) and ``diff`` (a digest of those changes, "")."""
    from voronav import __version__

    out: dict[str, Any] = {"version": str(__version__), "commit": "", "dirty": None, "diff": ""}
    head = _git("rev-parse", "HEAD")
    if head is None or not (PACKAGE_DIR / ".git").exists():
        return out
    out["commit"] = head.strip()
    digest = hashlib.sha256()
    diff = _git("diff", "HEAD", "--no-color", "--", ".") or ""
    digest.update(diff.encode())
    untracked = (_git("ls-files", "--others", "--exclude-standard", "--", "*.py") or "").split()
    for name in sorted(untracked):  # a new module not yet added changes what runs as much as an edit
        try:
            digest.update(name.encode() + b"\0" + (PACKAGE_DIR / name).read_bytes())
        except OSError:
            continue
    out["dirty"] = bool(diff or untracked)
    if out["dirty"]:
        out["diff"] = digest.hexdigest()[:8]
    return out


def code_id(version: dict[str, Any] | None = None) -> str:
    """The one string naming the code (see the module docstring)."""
    v = code_version() if version is None else version
    text = str(v.get("version") or "0+unknown")
    if v.get("commit"):
        text += f"+g{str(v['commit'])[:12]}"
        if v.get("dirty"):
            text += f".dirty.{v.get('diff') or 'unknown'}"
    return text


def provenance(scenario, variant: str | None = None, config=None) -> dict[str, Any]:
    """The columns a table row (and the metadata a recording) gets: ``code`` (:func:`code_id`), ``code_commit``,
    ``code_dirty`` and ``run_digest``."""
    v = code_version()
    return {"code": code_id(v), "code_commit": v["commit"], "code_dirty": "" if v["dirty"] is None else v["dirty"],
            "run_digest": run_digest(scenario, variant, config)}


def run_digest(scenario, variant: str | None = None, config=None) -> str:
    """A 16-hex-digit digest of what shapes a run's result: the resolved scenario without its name and source
    path (where the file lay does not change the run), the variant (default: the scenario's) and the agent's
    parameters (default: what a run of the scenario uses, ``AgentConfig.from_scenario``)."""
    from voronav.world.scenario import scenario_to_dict

    if config is None:  # imported here: the world layer does not otherwise depend on the agent's
        from voronav.agent.core import AgentConfig

        config = AgentConfig.from_scenario(scenario, variant)
    variant = variant or config.variant
    sc = scenario_to_dict(scenario)
    for key in ("name", "source"):
        sc.pop(key, None)
    doc = {"scenario": sc, "variant": str(variant),
           "config": dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config}
    text = json.dumps(doc, sort_keys=True, default=_plain, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return str(value)


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(PACKAGE_DIR), *args], capture_output=True, text=True, timeout=10,
                              check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


PROVENANCE_COLUMNS = ("code", "code_commit", "code_dirty", "run_digest")


def versions_of(rows) -> dict[str, int]:
    """How many rows each code id made (rows from before provenance was recorded count as "unknown")."""
    out: dict[str, int] = {}
    for r in rows:
        key = str(r.get("code") or "unknown")
        out[key] = out.get(key, 0) + 1
    return out


def describe_versions(rows) -> str:
    """One line: how many code versions made the rows, and which (most rows first)."""
    counts = versions_of(rows)
    if not counts:
        return "no rows"
    parts = ", ".join(f"{k} ({n} row{'s' if n != 1 else ''})" for k, n in
                      sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
    return f"{len(counts)} code version{'s' if len(counts) != 1 else ''}: {parts}"


def check_resume(path, rows, *, allow_mixed: bool, what: str = "CSV") -> int:
    """Before appending rows made by this code to ``rows`` (a table's rows so far): the number of them from
    other code. Raises VoronavError naming the count and the versions unless ``allow_mixed``; with it, warns
    on stderr. 0 when every row is this code's (or there are none)."""
    import sys

    from voronav.world.errors import VoronavError

    here = code_id()
    other = [r for r in rows if str(r.get("code") or "unknown") != here]
    if not other:
        return 0
    msg = (f"{path}: {len(other)} of its {len(rows)} rows came from other code than this ({here}); "
           f"the {what} holds {describe_versions(rows)}")
    if not allow_mixed:
        raise VoronavError(msg + "; write to a new file, or pass --allow-mixed to add rows anyway")
    print(f"voronav: warning: {msg}; adding rows anyway (--allow-mixed)", file=sys.stderr)
    return len(other)
