"""Tests for agent.primitives: lattice headings, primitive invariants, symmetry, file I/O."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from voronav.agent import primitives as P
from voronav.agent.primitives import (
    NUM_HEADINGS,
    PrimitiveSet,
    generate_primitives,
    heading_angles,
    heading_vector,
    load_primitives,
    nearest_heading,
    primitive_set,
    save_primitives,
)
from voronav.world.errors import PrimitiveError

DATA_DIR = Path(P.__file__).resolve().parent / "data"
SHIPPED = {
    "res0.25": DATA_DIR / "primitives_res0.25_r0.5.json",
    "res0.1": DATA_DIR / "primitives_res0.1_r0.5.json",
}
SAMPLE_STEP = 0.05
BASE_KINDS = {"straight", "long_straight", "arc_left", "arc_right", "turn_left", "turn_right"}


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module", params=["res0.25", "res0.1", "generated_rev"])
def pset(request: pytest.FixtureRequest) -> PrimitiveSet:
    if request.param == "generated_rev":
        return generate_primitives(resolution=0.25, turning_radius=0.5, reverse=True)
    return load_primitives(SHIPPED[request.param])


@pytest.fixture(scope="module")
def shipped_text() -> str:
    return SHIPPED["res0.25"].read_text(encoding="utf-8")


# --------------------------------------------------------------------------- headings


def test_heading_angles_are_lattice_aligned() -> None:
    angles = heading_angles()
    assert angles.shape == (NUM_HEADINGS,) and NUM_HEADINGS == 16
    assert np.all(angles >= 0) and np.all(angles < 2 * np.pi)
    assert np.all(np.diff(angles) > 0)
    for k in range(NUM_HEADINGS):
        vx, vy = heading_vector(k)
        assert math.atan2(vy, vx) % (2 * math.pi) == pytest.approx(angles[k], abs=1e-12)
    assert heading_vector(0) == (1, 0)
    assert heading_vector(1) == (2, 1)
    assert heading_vector(2) == (1, 1)
    assert heading_vector(3) == (1, 2)
    assert heading_vector(5) == (-1, 2)
    assert heading_vector(15) == (2, -1)


def test_nearest_heading() -> None:
    angles = heading_angles()
    for k in range(NUM_HEADINGS):
        assert nearest_heading(angles[k]) == k
        assert nearest_heading(angles[k] + 0.05) == k
        assert nearest_heading(angles[k] - 0.05 + 4 * math.pi) == k
    assert nearest_heading(-0.01) == 0
    assert nearest_heading(2 * math.pi - 0.01) == 0


# --------------------------------------------------------------------------- invariants


def test_endpoints_on_lattice_and_headings(pset: PrimitiveSet) -> None:
    angles = heading_angles()
    res = pset.resolution
    for p in pset.primitives:
        assert isinstance(p.dx, int) and isinstance(p.dy, int)
        s = p.samples
        assert s.dtype == np.float64 and s.ndim == 2 and s.shape[1] == 3
        assert s[0, 0] == 0.0 and s[0, 1] == 0.0
        assert s[-1, 0] == pytest.approx(p.dx * res, abs=1e-9)
        assert s[-1, 1] == pytest.approx(p.dy * res, abs=1e-9)
        assert s[0, 2] == pytest.approx(angles[p.start_heading], abs=1e-9)
        assert abs(_wrap(s[-1, 2] - angles[p.end_heading])) < 1e-9
        assert p.turning == pytest.approx(s[-1, 2] - s[0, 2], abs=1e-8)


def test_curvature_bounded(pset: PrimitiveSet) -> None:
    kappa_max = 1.0 / pset.turning_radius * (1 + 1e-3)
    for p in pset.primitives:
        if p.kind.startswith("turn_"):
            continue
        step = np.hypot(np.diff(p.samples[:, 0]), np.diff(p.samples[:, 1]))
        dth = np.abs(np.diff(p.samples[:, 2]))
        moving = step > 1e-9
        assert np.all(dth[moving] / step[moving] <= kappa_max), (p.id, p.kind)


def test_samples_have_no_gaps(pset: PrimitiveSet) -> None:
    for p in pset.primitives:
        step = np.hypot(np.diff(p.samples[:, 0]), np.diff(p.samples[:, 1]))
        assert np.all(step <= SAMPLE_STEP + 1e-9), (p.id, p.kind, step.max())
        assert np.all(np.abs(np.diff(p.samples[:, 2])) <= 0.2 + 1e-9), (p.id, p.kind)


def test_turn_in_place(pset: PrimitiveSet) -> None:
    for p in pset.primitives:
        if p.kind.startswith("turn_"):
            assert (p.dx, p.dy, p.length) == (0, 0, 0.0)
            assert np.all(p.samples[:, :2] == 0.0)
            assert len(p.samples) >= 3
            assert p.cost == pytest.approx(abs(p.turning) / pset.omega_max, abs=1e-8)


def test_every_heading_has_the_full_set_and_no_loops(pset: PrimitiveSet) -> None:
    angles = heading_angles()
    expected = BASE_KINDS | ({"reverse"} if pset.reverse else set())
    for k in range(NUM_HEADINGS):
        prims = pset.by_heading(k)
        kinds = [p.kind for p in prims]
        assert sorted(kinds) == sorted(expected), k
        for p in prims:
            assert p.start_heading == k
            delta = float(_wrap(angles[p.end_heading] - angles[k]))
            assert p.turning == pytest.approx(delta, abs=1e-8)
            assert abs(p.turning) <= math.pi / 8 * 1.2
            total = float(np.sum(np.abs(np.diff(p.samples[:, 2]))))
            assert total == pytest.approx(abs(delta), abs=1e-3), (p.id, p.kind)
            if p.kind in ("straight", "long_straight", "reverse"):
                vx, vy = heading_vector(k)
                sign = -1 if p.kind == "reverse" else 1
                m = p.dx // vx if vx else p.dy // vy
                assert (p.dx, p.dy) == (sign * abs(m) * vx, sign * abs(m) * vy)
                assert np.all(p.samples[:, 2] == p.samples[0, 2])
    assert [p.id for p in pset.primitives] == list(range(len(pset.primitives)))


def test_costs(pset: PrimitiveSet) -> None:
    arc_speed = min(pset.v_max, pset.omega_max * pset.turning_radius)
    for p in pset.primitives:
        if p.kind in ("straight", "long_straight"):
            assert p.length == pytest.approx(math.hypot(p.dx, p.dy) * pset.resolution, abs=1e-8)
            assert p.cost == pytest.approx(p.length / pset.v_max, abs=1e-8)
        elif p.kind.startswith("arc_"):
            assert p.length >= math.hypot(p.dx, p.dy) * pset.resolution - 1e-9
            assert p.cost == pytest.approx(p.length / arc_speed, abs=1e-8)
        elif p.kind == "reverse":
            assert p.cost == pytest.approx(2.0 * p.length / pset.v_max, abs=1e-8)


# --------------------------------------------------------------------------- symmetry


def _rot(samples: np.ndarray) -> np.ndarray:
    return np.column_stack((-samples[:, 1], samples[:, 0], samples[:, 2] + np.pi / 2))


def _same_samples(a: np.ndarray, b: np.ndarray) -> bool:
    return (
        a.shape == b.shape
        and np.allclose(a[:, :2], b[:, :2], atol=1e-9, rtol=0)
        and np.all(np.abs(_wrap(a[:, 2] - b[:, 2])) < 1e-5)
    )


def test_symmetric_under_quarter_rotation(pset: PrimitiveSet) -> None:
    for k in range(NUM_HEADINGS):
        targets = pset.by_heading(k + 4)
        for p in pset.by_heading(k):
            matches = [
                q
                for q in targets
                if q.kind == p.kind
                and (q.dx, q.dy) == (-p.dy, p.dx)
                and q.end_heading == (p.end_heading + 4) % NUM_HEADINGS
                and q.cost == p.cost
                and q.length == p.length
                and _same_samples(_rot(p.samples), q.samples)
            ]
            assert len(matches) == 1, (p.id, p.kind)


def test_mirror_symmetry_of_first_quadrant(pset: PrimitiveSet) -> None:
    def find(k: int, kind: str):
        (p,) = [p for p in pset.by_heading(k) if p.kind == kind]
        return p

    swap = {"arc_left": "arc_right", "arc_right": "arc_left"}
    for kind in swap:
        # Heading 3 is heading 1 reflected about the diagonal.
        p1, p3 = find(1, kind), find(3, swap[kind])
        assert (p3.dx, p3.dy) == (p1.dy, p1.dx) and p3.length == p1.length
        mirrored = np.column_stack((p1.samples[:, 1], p1.samples[:, 0], np.pi / 2 - p1.samples[:, 2]))
        assert _same_samples(mirrored, p3.samples)
    # Heading 0's right arc is its left arc reflected about the x axis.
    left, right = find(0, "arc_left"), find(0, "arc_right")
    assert (right.dx, right.dy) == (left.dx, -left.dy) and right.length == left.length
    assert _same_samples(left.samples * [1, -1, -1], right.samples)


# --------------------------------------------------------------------------- file I/O


def test_round_trip(pset: PrimitiveSet, tmp_path: Path) -> None:
    path = tmp_path / "p.json"
    save_primitives(pset, path)
    loaded = load_primitives(path)
    assert loaded == pset
    assert loaded.digest() == pset.digest()
    again = tmp_path / "q.json"
    save_primitives(loaded, again)
    assert again.read_bytes() == path.read_bytes()


def test_samples_are_read_only(pset: PrimitiveSet) -> None:
    with pytest.raises(ValueError):
        pset.primitives[0].samples[0, 0] = 1.0


def test_generation_is_deterministic(tmp_path: Path) -> None:
    a = generate_primitives(resolution=0.1, reverse=True)
    b = generate_primitives(resolution=0.1, reverse=True)
    assert a == b and a.digest() == b.digest()
    save_primitives(a, tmp_path / "a.json")
    save_primitives(b, tmp_path / "b.json")
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert a.digest() != generate_primitives(resolution=0.1).digest()


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_files_are_up_to_date(name: str) -> None:
    shipped = load_primitives(SHIPPED[name])
    fresh = generate_primitives(resolution=shipped.resolution, turning_radius=shipped.turning_radius)
    assert (shipped.v_max, shipped.omega_max, shipped.reverse) == (1.0, 2.0, False)
    assert len(fresh.primitives) == len(shipped.primitives)
    for a, b in zip(fresh.primitives, shipped.primitives):
        key_a = (a.kind, a.start_heading, a.end_heading, a.dx, a.dy)
        assert key_a == (b.kind, b.start_heading, b.end_heading, b.dx, b.dy)
        assert a.length == pytest.approx(b.length, abs=1e-6)
        assert a.samples.shape == b.samples.shape


def _mutated(text: str, mutate) -> str:
    data = json.loads(text)
    mutate(data)
    return json.dumps(data)


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _del(key):
    return lambda d: d.pop(key)


def _prim(i, key, value):
    return lambda d: d["primitives"][i].__setitem__(key, value)


def _move_last_sample(d):
    d["primitives"][2]["samples"][-1][0] += 0.1


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (_set("format", "something-else"), "format"),
        (_set("version", 2), "version"),
        (_del("resolution"), "missing key 'resolution'"),
        (_set("resolution", "0.25"), "resolution: expected a number"),
        (_set("resolution", -1.0), "resolution: must be > 0"),
        (_set("reverse", 1), "reverse: expected true or false"),
        (_set("num_headings", 8), "num_headings"),
        (_set("heading_angles", [0.0] * 16), "heading_angles"),
        (_set("primitives", {}), "primitives: expected a list"),
        (lambda d: d["primitives"][3].pop("samples"), "primitives[3]: missing key 'samples'"),
        (_prim(2, "dx", 1.5), "primitives[2].dx: expected an integer"),
        (_prim(2, "dx", True), "primitives[2].dx: expected an integer"),
        (_prim(4, "kind", "teleport"), "primitives[4].kind: unknown kind"),
        (_prim(4, "kind", "reverse"), "primitives[4].kind"),
        (_prim(2, "end_heading", 5), "primitives[2].end_heading"),
        (_prim(5, "id", 7), "primitives[5].id"),
        (_prim(5, "start_heading", 16), "primitives[5].start_heading"),
        (_prim(1, "cost", -1.0), "primitives[1].cost: must be >= 0"),
        (_prim(1, "samples", [[0, 0, 0]]), "primitives[1].samples"),
        (_prim(1, "samples", [[0, 0, 0], [1, 0]]), "primitives[1].samples"),
        (_move_last_sample, "last sample"),
    ],
)
def test_loader_rejects_bad_files(tmp_path: Path, shipped_text: str, mutate, expected: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(_mutated(shipped_text, mutate), encoding="utf-8")
    with pytest.raises(PrimitiveError) as info:
        load_primitives(path)
    message = str(info.value)
    assert str(path) in message
    assert expected in message


@pytest.mark.parametrize(
    ("content", "expected"),
    [(None, "cannot read"), ("{not json", "not valid JSON"), ("[1, 2]", "JSON object")],
)
def test_loader_rejects_unreadable_files(tmp_path: Path, content: str | None, expected: str) -> None:
    path = tmp_path / "bad.json"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    with pytest.raises(PrimitiveError) as info:
        load_primitives(path)
    assert str(path) in str(info.value) and expected in str(info.value)


def test_generate_rejects_bad_parameters() -> None:
    with pytest.raises(PrimitiveError, match="resolution"):
        generate_primitives(resolution=0.0)
    with pytest.raises(PrimitiveError, match="turning_radius"):
        generate_primitives(turning_radius=-1.0)


# --------------------------------------------------------------------------- lookup & CLI


@pytest.fixture
def isolated_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("VORONAV_CACHE", str(cache))
    primitive_set.cache_clear()
    yield cache
    primitive_set.cache_clear()


def test_primitive_set_uses_shipped_file(isolated_cache: Path) -> None:
    assert primitive_set() == load_primitives(SHIPPED["res0.25"])
    assert primitive_set(resolution=0.1) == load_primitives(SHIPPED["res0.1"])
    assert primitive_set() is primitive_set()
    assert not isolated_cache.exists()


def test_primitive_set_generates_and_caches(isolated_cache: Path) -> None:
    first = primitive_set(resolution=0.2, turning_radius=0.5, reverse=True)
    files = list(isolated_cache.glob("*.json"))
    assert len(files) == 1
    assert first.reverse and first.resolution == 0.2
    primitive_set.cache_clear()
    assert primitive_set(resolution=0.2, turning_radius=0.5, reverse=True) == first
    # A corrupt cache entry is regenerated rather than trusted.
    files[0].write_text("garbage", encoding="utf-8")
    primitive_set.cache_clear()
    assert primitive_set(resolution=0.2, turning_radius=0.5, reverse=True) == first
    assert load_primitives(files[0]) == first


def test_cli_writes_file(tmp_path: Path) -> None:
    out = tmp_path / "cli.json"
    assert P.main(["--resolution", "0.25", "--turning-radius", "0.5", "--reverse", "-o", str(out)]) == 0
    loaded = load_primitives(out)
    assert loaded.reverse and len(loaded.primitives) == 7 * NUM_HEADINGS


def test_write_default_data_writes_the_shipped_names(tmp_path: Path) -> None:
    written = P.write_default_data(tmp_path)
    assert sorted(p.name for p in written) == sorted(p.name for p in SHIPPED.values())
    for path in written:
        # Exact equality with the shipped file would tie the test to this platform's libm.
        assert len(load_primitives(path).primitives) == 6 * NUM_HEADINGS
