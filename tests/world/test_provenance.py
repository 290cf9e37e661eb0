"""Which code made a result (world/provenance.py): the code id, the run digest, and resuming a table refusing to
mix rows from other code."""

import csv
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from voronav.tools import sweep as sweep_mod
from voronav.tools.sweep import COLUMNS, expand_grid, read_rows, run_sweep
from voronav.world import provenance as prov
from voronav.world.errors import VoronavError
from voronav.world.scenario import ChannelModel, ChannelSpec, load_scenario

ROOM = str(Path(__file__).resolve().parents[1] / "data" / "e2e_room.toml")


def test_the_code_id_names_version_commit_and_a_digest_of_uncommitted_changes():
    clean = {"version": "0.1.0", "commit": "f05960972f0c4a64188d062ad303ca9f57554b4f", "dirty": False, "diff": ""}
    assert prov.code_id(clean) == "0.1.0+gf05960972f0c"
    dirty = {**clean, "dirty": True, "diff": "8a77cb3d"}
    assert prov.code_id(dirty) == "0.1.0+gf05960972f0c.dirty.8a77cb3d"
    assert prov.code_id({"version": "0.1.0", "commit": "", "dirty": None, "diff": ""}) == "0.1.0"


def test_this_checkout_is_named_by_its_head():
    v = prov.code_version()
    head = subprocess.run(["git", "-C", str(prov.PACKAGE_DIR), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode != 0:  # an installed wheel: no commit, no dirty flag
        assert v["commit"] == "" and v["dirty"] is None
        return
    assert v["commit"] == head.stdout.strip()
    status = subprocess.run(["git", "-C", str(prov.PACKAGE_DIR), "status", "--porcelain", "--untracked-files=no"],
                            capture_output=True, text=True).stdout
    if status.strip():  # a tracked file changed: dirty, with a digest
        assert v["dirty"] is True and len(v["diff"]) == 8
    assert prov.code_id().startswith(f"{v['version']}+g{v['commit'][:12]}")


def test_the_run_digest_changes_with_what_shapes_the_result_and_not_with_the_name():
    sc = load_scenario("env1", agents=4, spacing=4.0)
    base = prov.run_digest(sc)
    assert len(base) == 16 and base == prov.run_digest(sc)
    assert prov.run_digest(replace(sc, name="renamed", source="elsewhere.toml")) == base
    assert prov.run_digest(sc, "commit") != base
    assert prov.run_digest(replace(sc, seed=sc.seed + 1)) != base
    lag = ChannelModel(ChannelSpec(delay_ms=500.0), ChannelSpec())
    assert prov.run_digest(replace(sc, channel=lag)) != base
    assert prov.run_digest(replace(sc, time_limit=77.0)) != base


def test_describe_versions_counts_rows_per_code():
    rows = [{"code": "a"}, {"code": "a"}, {"code": "b"}, {}]
    assert prov.versions_of(rows) == {"a": 2, "b": 1, "unknown": 1}
    assert prov.describe_versions(rows) == "3 code versions: a (2 rows), b (1 row), unknown (1 row)"


def _other_code_csv(path: Path) -> None:
    """A sweep CSV with one row made by other code."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerow({"run_id": "older-row", "env": ROOM, "agents": 4, "spacing": 4.0, "variant": "full",
                    "beacon_delay_ms": 0, "resv_delay_ms": 0, "jitter_ms": 0, "loss": 0, "seed": 9,
                    "success_rate": 1.0, "code": "0.0.9+gdeadbeefdead", "run_digest": "0" * 16})


def test_resuming_a_csv_of_other_code_is_refused_unless_allowed(tmp_path, monkeypatch, capsys):
    out = tmp_path / "mixed.csv"
    _other_code_csv(out)
    point = expand_grid(envs=[ROOM], agents=[], spacings=[], variants=["full"], delays=[0.0], losses=[0.0],
                        seeds=[0])
    ran = []
    monkeypatch.setattr(sweep_mod, "run_point", lambda p, *a: ran.append(p) or {"run_id": p.run_id, "success_rate": 1.0,
                                                                                  **prov.provenance(p.scenario())})
    with pytest.raises(VoronavError, match=r"1 of its 1 rows came from other code.*--allow-mixed"):
        run_sweep(point, out, jobs=1, progress=False, record=False)
    assert ran == [] and len(read_rows(out)) == 1  # nothing ran, nothing was written
    rows, made = run_sweep(point, out, jobs=1, progress=False, record=False, allow_mixed=True)
    assert made == 1 and len(rows) == 2 and "adding rows anyway" in capsys.readouterr().err
    assert prov.versions_of(rows) == {"0.0.9+gdeadbeefdead": 1, prov.code_id(): 1}
    # a CSV this code made resumes without a word
    again, made = run_sweep(point, tmp_path / "fresh.csv", jobs=1, progress=False, record=False)
    assert made == 1 and prov.check_resume(tmp_path / "fresh.csv", again, allow_mixed=False) == 0


def test_a_real_sweep_row_says_which_code_and_inputs_made_it(tmp_path):
    point = expand_grid(envs=[ROOM], agents=[], spacings=[], variants=["bvc"], delays=[0.0], losses=[0.0],
                        seeds=[0])
    rows, made = run_sweep(point, tmp_path / "one.csv", jobs=1, progress=False, record=False)
    assert made == 1
    row = rows[0]
    assert row["code"] == prov.code_id() and row["run_digest"] == prov.run_digest(point[0].scenario())
