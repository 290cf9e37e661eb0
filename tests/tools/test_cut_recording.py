"""A recording cut off by a crash (issue 13.6): what was on disk is read back, up to the last flush (2 s)."""

import shutil
import time

import pytest

from voronav.tools.cli import main
from voronav.tools.inprocess import run_recorded
from voronav.tools.runfile import RunFileError, load_run
from voronav.world.scenario import load_scenario


def test_a_copy_taken_mid_run_reads_back_to_within_the_flush_interval(tmp_path, capsys):
    """The bytes on disk at a moment of the run are what a kill -9 would leave: a copy taken 2.5 s of wall time
    after the run passed sim time T holds every state up to T, and says it was cut short."""
    mcap, cut = tmp_path / "run.mcap", tmp_path / "cut.mcap"
    seen: dict = {}

    def progress(t, arrived, collided):
        if "t" not in seen and t >= 3.0:
            seen.update(t=t, wall=time.monotonic())
            # hold the run here until 2.5 s of wall time have passed (a fast machine would otherwise finish the
            # whole run within them): the next tick is then past the 2 s flush interval and flushes
            time.sleep(2.5)
        elif "t" in seen and "copied" not in seen and time.monotonic() - seen["wall"] >= 2.5:
            shutil.copyfile(mcap, cut)
            seen["copied"] = t

    run_recorded(load_scenario("env1", agents=6), mcap, progress=progress)
    assert "copied" in seen, "the run ended before 2.5 s of wall time passed after sim time 3"
    whole, part = load_run(mcap), load_run(cut)
    assert not whole.cut_short and part.cut_short
    assert seen["t"] <= part.cut_at <= seen["copied"]
    n = len(part.times)
    assert (part.states["x"] == whole.states["x"][:n]).all()  # what was read is the run, exactly
    assert main(["report", str(cut), "--json"]) == 0
    err = capsys.readouterr().err
    assert f"cut short at t = {part.cut_at:g} s" in err


def test_a_file_cut_before_any_state_is_named(tmp_path):
    mcap = tmp_path / "run.mcap"
    run_recorded(load_scenario("env1", agents=2), mcap)
    cut = tmp_path / "head.mcap"
    cut.write_bytes(mcap.read_bytes()[:200])
    with pytest.raises(RunFileError):
        load_run(cut)
