"""The lag study's instruments: sweeps (CSV, resume, summary), plots, the analysis loader, animations."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from voronav.tools.cli import main
from voronav.tools.inprocess import run_inprocess
from voronav.tools.runfile import load_run, recompute_metrics, table
from voronav.tools.sweep import COLUMNS, _parse, expand_grid, read_rows, run_sweep, summarize
from voronav.world.corridors import scenario_corridors
from voronav.world.errors import VoronavError
from voronav.world.recording import RunRecorder
from voronav.world.scenario import load_scenario

ROOM = str(Path(__file__).resolve().parents[1] / "data" / "e2e_room.toml")


def _grid(seeds=(0, 1)):
    return expand_grid(envs=[ROOM], agents=[], spacings=[], variants=["bvc", "full"], delays=[0.0, 200.0],
                       losses=[0.3], seeds=list(seeds))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s.csv"
    rows, made = run_sweep(_grid(), out, jobs=1, progress=False)
    return out, rows, made


@pytest.mark.slow
def test_one_row_per_run_with_every_column(sweep):
    out, rows, made = sweep
    assert made == 8 and len(rows) == 8
    with open(out, newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header) == COLUMNS
    assert len({r["run_id"] for r in rows}) == 8
    for r in rows:
        assert r["variant"] in ("bvc", "full") and r["beacon_delay_ms"] in (0.0, 200.0)
        assert r["resv_delay_ms"] == r["beacon_delay_ms"] and r["loss"] == 0.3 and r["agents"] == 4
        assert 0.0 <= r["success_rate"] <= 1.0 and r["runner"] == "inprocess"
        assert r["collided_fraction"] == r["collided"] / 4
        assert Path(r["mcap"]).stat().st_size > 0
    # the channel model is applied: a lossy channel drops messages
    assert all(r["messages_dropped"] > 0 for r in rows)


def test_resuming_runs_nothing_twice(sweep):
    out, rows, _ = sweep
    again, made = run_sweep(_grid(), out, jobs=1, progress=False)
    assert made == 0 and len(again) == 8
    more, made = run_sweep(_grid(seeds=(0, 1, 2)), out, jobs=1, progress=False)
    assert made == 4 and len(more) == 12
    assert len({r["run_id"] for r in more}) == 12


def test_summary_over_seeds(sweep):
    _, rows, _ = sweep
    summary = summarize(rows)
    assert len(summary) == 4 and all(s["seeds"] == 2 for s in summary)
    for s in summary:
        mine = [r["success_rate"] for r in rows if r["variant"] == s["variant"]
                and r["beacon_delay_ms"] == s["beacon_delay_ms"]]
        assert s["success_rate_mean"] == pytest.approx(np.mean(mine))
        assert s["success_rate_min"] == min(mine) and s["success_rate_max"] == max(mine)


def _drop_columns(src: Path, dst: Path, gone: tuple[str, ...]) -> list[dict]:
    """A copy of a sweep CSV as an older version wrote it: without the columns ``gone``."""
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    header = [c for c in COLUMNS if c not in gone]
    with open(dst, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return rows


GONE = ("robot_contact", "obstacle_contact")


def test_an_older_csv_is_upgraded_then_appended(sweep, tmp_path):
    out, _, _ = sweep
    old = tmp_path / "old.csv"
    rows = _drop_columns(out, old, GONE)
    (tmp_path / "old").mkdir()
    more = expand_grid(envs=[ROOM], agents=[], spacings=[], variants=["full"], delays=[0.0], losses=[0.0],
                       seeds=[5])
    got, made = run_sweep(more, old, jobs=1, progress=False, record=False)
    assert made == 1 and len(got) == len(rows) + 1
    with open(old, newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header) == COLUMNS
    by_id = {r["run_id"]: r for r in got}
    for r in rows:  # every old value stays in its column; the columns it lacked are empty
        mine = by_id[r["run_id"]]
        assert all(mine[c] == _parse(r[c]) for c in COLUMNS if c not in GONE)
        assert all(mine[c] is None for c in GONE)
    assert by_id[more[0].run_id]["robot_contact"] == 0


def test_rescore_fills_missing_metrics_from_the_recordings(sweep, tmp_path, capsys):
    out, _, _ = sweep
    old = tmp_path / "old.csv"
    rows = _drop_columns(out, old, GONE)
    assert main(["rescore", str(old), "--jobs", "1", "--quiet"]) == 0
    assert f"filled the missing metrics of {len(rows)} runs" in capsys.readouterr().out
    truth = {r["run_id"]: r for r in read_rows(out)}
    again = read_rows(old)
    assert len(again) == len(rows)
    for r in again:
        assert all(r[c] == truth[r["run_id"]][c] for c in COLUMNS), r["run_id"]
    assert any(r["robot_contact"] > 0 for r in again)  # plain bvc at 200 ms with 30 % loss collides


def test_markdown_table_of_the_summary(sweep, capsys):
    out, rows, _ = sweep
    assert main(["summary", str(out), "--markdown"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| variant | 0 ms | 200 ms |"
    body = {line.split(" | ")[0].strip("| "): line.strip("| ").split(" | ")[1:] for line in lines[2:]}
    assert set(body) == {"bvc", "full"}
    for s in summarize(rows):
        col = 0 if s["beacon_delay_ms"] == 0 else 1
        sr, rest = body[s["variant"]][col].split(" (")
        assert float(sr) == pytest.approx(s["success_rate_mean"], abs=0.005)
        cf, df = rest.rstrip(")").split("/")
        assert float(cf) == pytest.approx(s["collided_fraction_mean"], abs=0.005)
        assert float(df) == pytest.approx(s["deadlocked_fraction_mean"], abs=0.005)
    assert main(["summary", str(out), "--markdown", "--across", "loss"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "| variant | delay ms | 0.3 |"


def test_summary_of_bad_input_is_named(tmp_path, sweep, capsys):
    out, _, _ = sweep
    assert main(["summary", str(tmp_path / "none.csv")]) == 2
    assert "no such sweep CSV" in capsys.readouterr().err
    assert main(["summary", str(out), "--markdown", "--across", "seed"]) == 2
    assert "cannot put 'seed' across" in capsys.readouterr().err


def test_plots_from_the_csv(sweep, capsys):
    out, _, _ = sweep
    assert main(["plot", str(out), "-o", str(out.with_name("fig"))]) == 0
    written = [Path(line.split(" ", 1)[1]) for line in capsys.readouterr().out.splitlines()
               if line.startswith("wrote ")]
    assert written and all(p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 10_000 for p in written)
    assert any("delay" in p.name for p in written)


def test_bad_grids_are_named():
    with pytest.raises(VoronavError, match="unknown variant"):
        expand_grid(envs=["env1"], agents=[5], spacings=[4.0], variants=["nope"])
    with pytest.raises(VoronavError, match="not both"):
        expand_grid(envs=["env1"], agents=[5], spacings=[4.0], variants=["full"], delays=[0.0],
                    beacon_delays=[100.0])
    with pytest.raises(VoronavError, match="loss"):
        expand_grid(envs=["env1"], agents=[5], spacings=[4.0], variants=["full"], losses=[1.5])


def test_a_csv_that_is_not_a_sweep(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(VoronavError, match="not a voronav sweep CSV"):
        read_rows(bad)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["bvc", "bvc-lag"])
def test_with_every_beacon_lost_bvc_sees_no_one_and_collides(tmp_path, variant):
    sc = load_scenario("env1", agents=10, variant=variant)
    from dataclasses import replace

    sc = replace(sc, channel=replace(sc.channel, beacons=replace(sc.channel.beacons, loss=1.0)))
    mcap = tmp_path / "lost.mcap"
    rec = RunRecorder(mcap, sc, scenario_corridors(sc),
                      meta={"variant": variant})
    res = run_inprocess(sc, sink=rec)
    rec.finish(res.metrics.to_dict())
    run = load_run(mcap)
    assert run.steps and all(s["neighbours"] == 0 for s in run.steps)
    assert res.metrics.collided > 0 and res.metrics.messages_delivered == 0


def test_loader_path_lengths_equal_the_report(tmp_path, capsys):
    mcap = tmp_path / "r.mcap"
    assert main(["run", ROOM, "--inprocess", "--quiet", "--json", "-o", str(mcap)]) == 0
    capsys.readouterr()
    run = load_run(mcap)
    lengths = run.path_lengths()
    arrived = run.states["arrived"][-1]
    rep = recompute_metrics(run)
    assert np.mean([lengths[int(r)] for r, a in zip(run.ids, arrived) if a]) == pytest.approx(rep.path_length)
    assert main(["report", str(mcap), "--csv", "paths"]) == 0
    rows = list(csv.DictReader(capsys.readouterr().out.splitlines()))
    assert {int(r["robot"]): float(r["path_length"]) for r in rows} == pytest.approx(lengths)
    assert main(["report", str(mcap), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["path_length"] == rep.path_length
    # the other tables
    poses = table(run, "poses")
    assert len(poses) == len(run.times) * len(run.ids)
    deliveries = table(run, "deliveries")
    assert deliveries and all(d["delay"] >= 0.1 - 1e-9 for d in deliveries)  # 100 ms delay plus the tick
    assert {e["kind"] for e in table(run, "events")} >= {"arrival"}


def test_animation_and_paths_picture(tmp_path, capsys):
    mcap = tmp_path / "a.mcap"
    assert main(["run", ROOM, "--inprocess", "--quiet", "-o", str(mcap)]) == 0
    gif = tmp_path / "a.gif"
    assert main(["animate", str(mcap), "-o", str(gif), "--every", "1.0", "--quiet"]) == 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames >= 5
    png = tmp_path / "paths.png"
    assert main(["plot", str(mcap), "-o", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["animate", str(mcap), "-o", str(tmp_path / "a.avi")]) == 2


def _layer(variant: str) -> str:
    """The layer of the method a study's row was re-made for: committed runs (`commit` and its ablations),
    corridors (`full`), or neither (the rest)."""
    from voronav.agent.variant import VariantFlags

    flags = VariantFlags.of(variant)
    return "commit" if flags.commit else "corridors" if flags.corridors else "cell"


def _versions_by_layer(rows) -> dict[str, dict]:
    """The code versions that made a study's rows, per :func:`_layer` (a change to one layer re-makes its rows
    only)."""
    from voronav.world.provenance import versions_of

    layers = sorted({_layer(r["variant"]) for r in rows})
    return {layer: versions_of([r for r in rows if _layer(r["variant"]) == layer]) for layer in layers}


def test_the_lag_study_table_is_the_committed_sweep():
    """docs/lag-study.md's table is `voronav summary --markdown` of docs/lag-sweep.csv, cell for cell: every
    variant of the study and the baselines, every cell of the grid. The rows of each layer (`commit`; `full`;
    the variants that book no corridor) were made by one code version each (a change to one layer re-makes its
    rows only; the re-runs below check that today's code makes every layer's), and the doc names each."""
    from voronav.tools.sweep import markdown_table

    repo = Path(__file__).resolve().parents[2]
    doc = (repo / "docs" / "lag-study.md").read_text()
    rows = read_rows(repo / "docs" / "lag-sweep.csv")
    assert len(rows) == 315  # 7 variants x 5 delays x 3 losses x 3 seeds
    assert {r["variant"] for r in rows} == {"commit", "full", "congestion", "bvc-lag", "bvc", "orca", "independent"}
    layers = _versions_by_layer(rows)
    assert set(layers) == {"commit", "corridors", "cell"}
    for versions in layers.values():
        assert len(versions) == 1 and "unknown" not in versions, layers
        assert f"`{next(iter(versions))}`" in doc, versions
    table = markdown_table(rows)
    assert table.splitlines()[0] == "| variant | loss | 0 ms | 100 ms | 200 ms | 500 ms | 1000 ms |"
    assert table in doc


def test_every_csv_of_the_lag_study_is_one_code_version_whose_cells_the_doc_quotes():
    """Each of the study's other grids (channels, jitter, ablations, env2, the MovingAI map) has its rows of
    `commit` (and its ablations) and of `full` made by the main table's version of that layer, and its other
    rows (jitter's `bvc-lag`) by one version docs/lag-study.md names (the main table's baselines' code with
    loops compiled to the same bits; that both make the same runs is what the re-runs below check).
    docs/lag-study.md's env2 and ablation cells (SR, makespan: means over seeds) are theirs."""
    from statistics import mean

    repo = Path(__file__).resolve().parents[2]
    doc = (repo / "docs" / "lag-study.md").read_text()
    main = _versions_by_layer(read_rows(repo / "docs" / "lag-sweep.csv"))
    for name in ("channels", "jitter", "ablation", "env2", "movingai"):
        rows = read_rows(repo / "docs" / f"lag-{name}.csv")
        for layer, versions in _versions_by_layer(rows).items():
            if layer == "cell":
                assert len(versions) == 1 and "unknown" not in versions, (name, versions)
                assert f"`{next(iter(versions))}`" in doc, (name, versions)
            else:
                assert versions == {next(iter(main[layer])): len([r for r in rows if _layer(r["variant"]) == layer])}, \
                    (name, layer, versions)
        if name in ("ablation", "env2"):
            cells: dict = {}
            for r in rows:
                cells.setdefault((r["variant"], float(r["beacon_delay_ms"])), []).append(r)
            for (variant, delay), rs in cells.items():
                sr, makespan = mean(float(r["success_rate"]) for r in rs), mean(float(r["makespan"]) for r in rs)
                assert f"{sr:.2f} ({makespan:.1f}" in doc, (name, variant, delay)


EXACT_COLUMNS = ("arrived", "collided", "deadlocked", "success_rate", "path_length", "makespan",
                 "mean_time_to_goal", "min_separation", "replans", "bookings_granted", "bookings_denied",
                 "messages_delivered", "messages_dropped", "robot_contact", "obstacle_contact")


def _rerun_exactly(tmp_path, row: dict) -> None:
    """Re-run a study's row from its parameters with today's code: the same inputs (run id, digest) and every
    metric of EXACT_COLUMNS exactly (lockstep runs are deterministic)."""
    from voronav.tools.sweep import run_point

    point = expand_grid(envs=[row["env"]], agents=[], spacings=[], variants=[row["variant"]],
                        beacon_delays=[row["beacon_delay_ms"]], resv_delays=[row["resv_delay_ms"]],
                        jitters=[row["jitter_ms"] or 0.0], losses=[row["loss"]], seeds=[row["seed"]])[0]
    assert point.run_id == row["run_id"]
    again = run_point(point, str(tmp_path), False, False)
    assert again["run_digest"] == row["run_digest"]  # the same inputs
    for col in EXACT_COLUMNS:
        assert _parse(str(again[col])) == row[col], (col, again[col], row[col])


@pytest.mark.slow
@pytest.mark.parametrize("variant, delay, loss, seed", [
    ("commit", 100.0, 0.1, 1),
    ("full", 500.0, 0.1, 1),  # the row that came out different when the study was made in parts
    ("congestion", 200.0, 0.3, 2),
])
def test_a_committed_lag_study_row_comes_out_the_same_with_todays_code(tmp_path, variant, delay, loss, seed):
    """docs/lag-sweep.csv was made by three versions of the code (its rows say which: one per layer, `commit`,
    `full`, the rest); re-running a few of its rows, of each, with today's code gives every
    metric exactly. When this fails the study is stale: re-make it (`voronav sweep`, see docs/lag-study.md)
    rather than editing the expectation."""
    repo = Path(__file__).resolve().parents[2]
    rows = read_rows(repo / "docs" / "lag-sweep.csv")
    assert all(len(versions) == 1 for versions in _versions_by_layer(rows).values())
    _rerun_exactly(tmp_path, next(r for r in rows if r["variant"] == variant and r["beacon_delay_ms"] == delay
                                  and r["loss"] == loss and r["seed"] == seed))


@pytest.mark.slow
@pytest.mark.parametrize("name, variant, beacon, resv, jitter, seed", [
    ("jitter", "full", 100.0, 100.0, 50.0, 1),  # rows that take seconds, not minutes
    ("jitter", "bvc-lag", 100.0, 100.0, 50.0, 1),  # a row of the other version (it books no corridor)
    ("channels", "commit", 0.0, 500.0, 0.0, 0),
    ("env2", "full", 0.0, 0.0, 0.0, 0),
])
def test_a_row_of_the_lag_studys_other_tables_comes_out_the_same_with_todays_code(tmp_path, name, variant, beacon,
                                                                                  resv, jitter, seed):
    """The other tables of the study (made by the version docs/lag-study.md names, when it is not the main
    table's) re-run exactly with today's code too: with the re-runs of the main table's rows, one behaviour made
    the whole study."""
    repo = Path(__file__).resolve().parents[2]
    rows = read_rows(repo / "docs" / f"lag-{name}.csv")
    _rerun_exactly(tmp_path, next(r for r in rows if r["variant"] == variant and r["beacon_delay_ms"] == beacon
                                  and r["resv_delay_ms"] == resv and (r["jitter_ms"] or 0.0) == jitter
                                  and r["seed"] == seed))


@pytest.mark.slow
def test_an_interrupted_sweep_keeps_the_runs_in_flight_and_resumes_the_rest(tmp_path):
    """Ctrl-C (SIGINT to the sweep only, as `kill -INT` sends it) stops new runs from starting, finishes the ones
    in flight and writes their rows, and exits 130; run again, the sweep makes exactly the rest."""
    import subprocess
    import sys

    from tests.e2e.conftest import interrupt, wait_for_children

    out = tmp_path / "s.csv"
    cmd = [sys.executable, "-m", "voronav", "sweep", "--env", "env1", "--agents", "3", "--variants", "full",
           "--delay", "0", "--seeds", "0,1,2,3,4,5", "--jobs", "2", "--no-mcap", "--quiet", "-o", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_children(proc, 2, 60)
    _, err = interrupt(proc, 300, until="finishing the")
    assert proc.returncode == 130, err
    assert "finishing the " in err, err
    in_flight = int(err.split("finishing the ")[1].split(" run(s)")[0])
    rows = read_rows(out)
    assert 1 <= in_flight < 6 and len(rows) == in_flight
    assert all(r["end_reason"] and r["success_rate"] == 1.0 for r in rows)  # whole runs, not cut short
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    rows = read_rows(out)
    assert sorted(r["seed"] for r in rows) == [0, 1, 2, 3, 4, 5]


@pytest.mark.e2e
def test_a_fleet_interrupted_mid_run_leaves_no_row(tmp_path):
    """Ctrl-C during a `--processes` sweep: the fleet stops part-way, and its partial run is not written as a
    row (it was, and the sweep went on to the next run); the sweep exits 130 and resuming makes the run whole."""
    import subprocess
    import sys

    from tests.e2e.conftest import interrupt, wait_for_children

    out = tmp_path / "f.csv"
    cmd = [sys.executable, "-m", "voronav", "sweep", "--env", "env1", "--agents", "3", "--variants", "full",
           "--delay", "0", "--seeds", "0,1", "--processes", "--no-mcap", "--quiet", "-o", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    wait_for_children(proc, 5, 120)  # the fleet is up: the world, the service and three robots
    _, err = interrupt(proc, 120)
    assert proc.returncode == 130, err
    assert read_rows(out) == []


@pytest.mark.slow
def test_an_interrupted_sweep_in_one_process_finishes_the_run_under_way(tmp_path):
    """With --jobs 1 the runs go one after another in the sweep's own process: the first Ctrl-C lets the run
    under way finish and keeps its row, and no other starts."""
    import subprocess
    import sys
    import time

    from tests.e2e.conftest import interrupt

    out = tmp_path / "one.csv"
    cmd = [sys.executable, "-m", "voronav", "sweep", "--env", "env1", "--agents", "3", "--variants", "full",
           "--delay", "0", "--seeds", "0,1,2", "--jobs", "1", "--no-mcap", "--quiet", "-o", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None and not (out.exists() and out.stat().st_size):
        time.sleep(0.05)  # polling for the CSV's header: the first run starts right after it (bounded)
    assert proc.poll() is None, proc.communicate()
    _, err = interrupt(proc, 300)
    assert proc.returncode == 130, err
    assert "finishing the run under way" in err
    rows = read_rows(out)
    assert len(rows) == 1 and rows[0]["seed"] == 0 and rows[0]["success_rate"] == 1.0


@pytest.mark.slow
def test_a_terminals_ctrl_c_while_the_workers_start_breaks_no_pool(tmp_path):
    """A terminal's Ctrl-C reaches the whole process group, the pool's workers too, and one still importing
    would die of it and break the pool (every run in flight lost, a traceback): the workers start with SIGINT
    ignored, so the sweep finishes the runs in flight and keeps them."""
    import subprocess
    import sys

    from tests.e2e.conftest import interrupt, wait_for_children

    # a signal that comes while the sweep submits is not seen (collect_runs ignores it there) and is sent again
    # 3 s later; runs of 3 robots take under 2 s, so 6 seeds could all be made by then (it happened, once)
    SEEDS = 24  # noqa: N806
    out = tmp_path / "g.csv"
    cmd = [sys.executable, "-m", "voronav", "sweep", "--env", "env1", "--agents", "3", "--variants", "full",
           "--delay", "0", "--seeds", ",".join(map(str, range(SEEDS))), "--jobs", "2", "--no-mcap", "--quiet", "-o",
           str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_for_children(proc, 2, 60)  # the workers are spawned: they are importing now
    _, err = interrupt(proc, 300, until="finishing the", group=True)  # the test's own group is apart
    assert proc.returncode == 130, err
    assert "BrokenProcessPool" not in err and "finishing the" in err
    rows = read_rows(out)
    assert 1 <= len(rows) < SEEDS and all(r["success_rate"] == 1.0 for r in rows)
