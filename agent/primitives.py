"""Motion primitives for a differential-drive (unicycle) robot on a 16-heading state lattice.

A lattice state is ``(x, y, k)``: a cell of a square grid of side ``resolution`` metres and one
of ``NUM_HEADINGS`` = 16 heading bins.  The headings are *lattice aligned* (as in nav2's
smac_planner lattice primitives) rather than uniformly spaced: in the first quadrant they point
along the grid vectors (1,0), (2,1), (1,1), (1,2), i.e. 0°, 26.565°, 45°, 63.435°, and heading
``k`` has angle ``(k // 4) * 90° + base[k % 4]``.  This makes every straight primitive exactly
straight and end exactly on a grid point.

For each start heading the set holds (see ``KINDS``):

* ``straight``      forward by 1x the heading's grid vector;
* ``long_straight`` forward by m x the grid vector, m = max(2, round(long_length / |vector|·res));
* ``arc_left`` / ``arc_right``  a loop-free forward Dubins path (turning radius r_min) to heading
  k+1 / k-1 ending on the shortest suitable grid point;
* ``turn_left`` / ``turn_right``  turn in place by one heading bin;
* ``reverse``       (only when generated with ``reverse=True``) backwards by 1x the grid vector.

Headings 0..3 are generated with OMPL (arcs of headings 0..3 that are mirror images of each
other are mirrored rather than searched twice); headings 4..15 are exact 90° rotations, so the
set is symmetric under the dihedral group of the square.

Costs are travel times in seconds: straight ``L / v_max``; arc ``L / min(v_max, ω_max·r_min)``;
turn in place ``|Δθ| / ω_max``; reverse ``reverse_penalty · L / v_max``.

File format (JSON, UTF-8, ``\\n`` line ends, byte-identical for identical inputs)
--------------------------------------------------------------------------------
A single object with the keys:

``format``          the string ``"voronav-primitives"``
``version``         the integer ``1``
``resolution``      lattice cell size in metres (number > 0)
``turning_radius``  minimum turning radius r_min in metres (number > 0)
``v_max``           maximum forward speed in m/s (number > 0)
``omega_max``       maximum turn rate in rad/s (number > 0)
``reverse``         whether reverse primitives are included (bool)
``num_headings``    the integer ``16``
``heading_angles``  the 16 heading angles in radians, in [0, 2π)
``primitives``      a list of objects, in id order, each with

    ``id``             index in the list (int)
    ``start_heading``  heading index 0..15 (int)
    ``end_heading``    heading index 0..15 (int)
    ``kind``           one of ``KINDS`` (str)
    ``dx``, ``dy``     end offset in lattice cells (int)
    ``length``         metres travelled, 0 for turns in place (number >= 0)
    ``cost``           travel time in seconds (number >= 0)
    ``turning``        signed total heading change in radians (number)
    ``samples``        ``[[x, y, θ], ...]`` relative to the start cell centre, rounded to 6
                       decimals; first row ``(0, 0, θ_start)``, last row
                       ``(dx·res, dy·res, θ_end)``, θ continuous (unwrapped) along the primitive.

The loader restores the exact endpoint rows (which rounding perturbs) from ``dx``, ``dy`` and
the heading angles, so a saved and reloaded set compares equal to the original.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from voronav.world.errors import PrimitiveError

NUM_HEADINGS = 16
FORMAT_TAG = "voronav-primitives"
FORMAT_VERSION = 1
KINDS: tuple[str, ...] = (
    "straight",
    "long_straight",
    "arc_left",
    "arc_right",
    "turn_left",
    "turn_right",
    "reverse",
)
DEFAULT_DATA_FILES: tuple[tuple[float, float], ...] = ((0.25, 0.5), (0.1, 0.5))
"""(resolution, turning_radius) of the data files shipped in ``agent/data``."""

_BASE_VECTORS: tuple[tuple[int, int], ...] = ((1, 0), (2, 1), (1, 1), (1, 2))
_BASE_ANGLES: tuple[float, ...] = (0.0, math.atan2(1, 2), math.pi / 4, math.atan2(2, 1))
_ANGLES: tuple[float, ...] = tuple(
    (k // 4) * (math.pi / 2) + _BASE_ANGLES[k % 4] for k in range(NUM_HEADINGS)
)
_TWO_PI = 2.0 * math.pi

_SAMPLE_DECIMALS = 6
# Scalars are rounded too so files do not depend on the last bits of the platform's libm.
_SCALAR_DECIMALS = 9
_MAX_TURN_STEP = 0.2  # rad between consecutive samples of a turn in place
_LOOP_TOL = 1e-3  # rad; a Dubins path turning more than |Δθ| + this contains a loop or S-bend
_ARC_SEARCH_BOX_M = 2.0
_ARC_MAX_LENGTH_FACTOR = 2.0
_SNAP_TOL = 1e-6  # > the 5e-7 rounding error of a sample, far below any real heading change
_ENDPOINT_TOL = 1e-5  # loader tolerance on endpoint rows (they are rounded to 6 decimals)
# Bump when the generator's output changes so stale cache files are not reused.
_GENERATOR_REVISION = 1
_DATA_DIR = Path(__file__).resolve().parent / "data"


# --------------------------------------------------------------------------- headings


def heading_angles() -> np.ndarray:
    """Return the 16 lattice-aligned heading angles in radians, in [0, 2π), indexed by heading."""
    return np.array(_ANGLES, dtype=np.float64)


def heading_vector(k: int) -> tuple[int, int]:
    """Return the primitive integer grid vector of heading ``k`` (taken modulo 16).

    For example ``heading_vector(1) == (2, 1)`` and ``heading_vector(5) == (-1, 2)``.
    """
    k = int(k) % NUM_HEADINGS
    return _rotate_offset(*_BASE_VECTORS[k % 4], k // 4)


def nearest_heading(theta: float) -> int:
    """Return the index of the heading closest to angle ``theta`` (radians, any range).

    Ties go to the lower index so the answer is deterministic.
    """
    best, best_err = 0, math.inf
    for k, a in enumerate(_ANGLES):
        err = abs(_wrap(theta - a))
        if err < best_err - 1e-12:
            best, best_err = k, err
    return best


def _wrap(angle: float) -> float:
    """Wrap an angle to [-π, π)."""
    return (angle + math.pi) % _TWO_PI - math.pi


def _heading_delta(start: int, end: int) -> float:
    """Signed smallest rotation from heading ``start`` to heading ``end``."""
    return _wrap(_ANGLES[end % NUM_HEADINGS] - _ANGLES[start % NUM_HEADINGS])


def _rotate_offset(dx: int, dy: int, quarters: int) -> tuple[int, int]:
    for _ in range(quarters % 4):
        dx, dy = -dy, dx
    return dx, dy


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Primitive:
    """One motion primitive from the centre of a cell at heading ``start_heading``.

    ``samples`` is a read-only ``(n, 3)`` float64 array of ``(x, y, θ)`` relative to the start
    cell centre; see the module docstring for its invariants.
    """

    id: int
    start_heading: int
    end_heading: int
    kind: str
    dx: int
    dy: int
    length: float
    cost: float
    turning: float
    samples: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        # Copy so the frozen record cannot be changed through an alias of the caller's array.
        arr = np.array(self.samples, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
            raise PrimitiveError(
                f"primitive {self.id} ({self.kind}): samples must have shape (n>=2, 3), got {arr.shape}"
            )
        arr.setflags(write=False)
        object.__setattr__(self, "samples", arr)

    def _key(self) -> tuple[Any, ...]:
        return (
            self.id,
            self.start_heading,
            self.end_heading,
            self.kind,
            self.dx,
            self.dy,
            self.length,
            self.cost,
            self.turning,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Primitive):
            return NotImplemented
        return self._key() == other._key() and np.array_equal(self.samples, other.samples)

    def __hash__(self) -> int:
        return hash((self._key(), self.samples.tobytes()))


@dataclass(frozen=True)
class PrimitiveSet:
    """An immutable primitive set for one (resolution, r_min, v_max, ω_max, reverse) setting."""

    resolution: float
    turning_radius: float
    v_max: float
    omega_max: float
    reverse: bool
    primitives: tuple[Primitive, ...] = field(repr=False)
    _by_heading: tuple[tuple[Primitive, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        prims = tuple(self.primitives)
        for i, p in enumerate(prims):
            if p.id != i:
                raise PrimitiveError(f"primitive at index {i} has id {p.id}; ids must equal indices")
            if not (0 <= p.start_heading < NUM_HEADINGS and 0 <= p.end_heading < NUM_HEADINGS):
                raise PrimitiveError(f"primitive {i}: heading out of range 0..{NUM_HEADINGS - 1}")
        object.__setattr__(self, "primitives", prims)
        # Precomputed because the planner asks for a heading's successors at every expansion.
        groups = tuple(
            tuple(p for p in prims if p.start_heading == k) for k in range(NUM_HEADINGS)
        )
        object.__setattr__(self, "_by_heading", groups)

    def by_heading(self, k: int) -> tuple[Primitive, ...]:
        """Return the primitives starting at heading ``k`` (taken modulo 16), in id order."""
        return self._by_heading[int(k) % NUM_HEADINGS]

    def digest(self) -> str:
        """Return a stable 16-hex-digit sha256 prefix of the set's file content (for cache keys)."""
        return hashlib.sha256(_serialize(self).encode("utf-8")).hexdigest()[:16]


# --------------------------------------------------------------------------- generation


def _finalize_samples(
    samples: np.ndarray, start: int, end: int, dx: int, dy: int, resolution: float
) -> np.ndarray:
    """Round samples to the file precision and pin the endpoint rows to their exact values.

    Used by both the generator and the loader so that a reloaded set equals the generated one.
    """
    out = np.round(np.asarray(samples, dtype=np.float64), _SAMPLE_DECIMALS) + 0.0  # +0.0: no -0.0
    out[0] = (0.0, 0.0, _ANGLES[start])
    end_angle = _ANGLES[end]
    turns = round((out[-1, 2] - end_angle) / _TWO_PI)
    out[-1] = (float(dx) * resolution, float(dy) * resolution, end_angle + turns * _TWO_PI)
    # Rounding leaves headings of straight stretches 5e-7 off the exact lattice angle; snap them
    # back so straights are exactly straight.  Idempotent on rounded input, so load == generate.
    for exact in (out[0, 2], out[-1, 2]):
        near = np.abs(out[:, 2] - exact) <= _SNAP_TOL
        out[near, 2] = exact
    return out


def _build(
    kind: str,
    start: int,
    end: int,
    dx: int,
    dy: int,
    length: float,
    cost: float,
    samples: np.ndarray,
    resolution: float,
) -> Primitive:
    s = _finalize_samples(samples, start, end, dx, dy, resolution)
    return Primitive(
        id=-1,
        start_heading=start,
        end_heading=end,
        kind=kind,
        dx=dx,
        dy=dy,
        length=round(length, _SCALAR_DECIMALS),
        cost=round(cost, _SCALAR_DECIMALS),
        turning=round(float(s[-1, 2] - s[0, 2]), _SCALAR_DECIMALS),
        samples=s,
    )


def _line_samples(theta: float, ex: float, ey: float, step: float) -> np.ndarray:
    n = max(1, math.ceil(math.hypot(ex, ey) / step - 1e-9))
    t = np.linspace(0.0, 1.0, n + 1)
    return np.column_stack((t * ex, t * ey, np.full(n + 1, theta)))


def _turn_samples(theta0: float, dtheta: float) -> np.ndarray:
    n = max(1, math.ceil(abs(dtheta) / _MAX_TURN_STEP - 1e-9))
    th = theta0 + np.linspace(0.0, dtheta, n + 1)
    return np.column_stack((np.zeros(n + 1), np.zeros(n + 1), th))


def _dubins_samples(space: Any, a: Any, b: Any, length: float, step: float, theta0: float) -> np.ndarray:
    n = max(1, math.ceil(length / step - 1e-9))
    out = space.allocState()
    rows = []
    for i in range(n + 1):
        space.interpolate(a, b, i / n, out)
        rows.append((out.getX(), out.getY(), out.getYaw()))
    arr = np.array(rows, dtype=np.float64)
    # OMPL wraps yaw; the primitive's θ must be continuous and start at the exact heading angle.
    arr[:, 2] = np.unwrap(arr[:, 2])
    arr[:, 2] += theta0 - arr[0, 2]
    return arr


def _search_arc(
    space: Any, start: int, end: int, resolution: float, turning_radius: float, step: float
) -> tuple[int, int, float, np.ndarray]:
    """Find the shortest loop-free Dubins path from heading ``start`` to ``end`` ending on a cell.

    Returns ``(dx, dy, length, raw_samples)``.
    """
    th0, th1 = _ANGLES[start], _ANGLES[end]
    dtheta = _heading_delta(start, end)
    box = math.ceil(max(_ARC_SEARCH_BOX_M, 4.0 * turning_radius) / resolution)
    a = space.allocState()
    a.setX(0.0)
    a.setY(0.0)
    a.setYaw(th0)
    b = space.allocState()
    b.setYaw(th1)
    candidates = []
    for dx in range(-box, box + 1):
        for dy in range(-box, box + 1):
            if dx == 0 and dy == 0:
                continue
            b.setX(dx * resolution)
            b.setY(dy * resolution)
            length = space.distance(a, b)
            if length <= _ARC_MAX_LENGTH_FACTOR * math.hypot(dx, dy) * resolution:
                # Rounded length first so ties break on integers, not on libm noise.
                candidates.append((round(length, _SCALAR_DECIMALS), dx * dx + dy * dy, dx, dy, length))
    candidates.sort()
    for _, _, dx, dy, length in candidates:
        b.setX(dx * resolution)
        b.setY(dy * resolution)
        samples = _dubins_samples(space, a, b, length, step, th0)
        total_turn = float(np.sum(np.abs(np.diff(samples[:, 2]))))
        if abs(total_turn - abs(dtheta)) > _LOOP_TOL:
            continue
        if math.hypot(samples[-1, 0] - dx * resolution, samples[-1, 1] - dy * resolution) > 1e-6:
            raise PrimitiveError(
                f"OMPL Dubins interpolation missed the end cell ({dx}, {dy}) for heading {start}->{end}"
            )
        return dx, dy, length, samples
    raise PrimitiveError(
        f"no loop-free Dubins arc from heading {start} to {end} within {box} cells "
        f"(resolution {resolution}, turning radius {turning_radius})"
    )


def _mirror_x(p: Primitive, start: int, end: int, resolution: float) -> Primitive:
    """Reflect about the x axis: (x, y, θ) -> (x, -y, -θ)."""
    s = p.samples * np.array([1.0, -1.0, -1.0])
    kind = {"arc_left": "arc_right", "arc_right": "arc_left"}[p.kind]
    return _build(kind, start, end, p.dx, -p.dy, p.length, p.cost, s, resolution)


def _mirror_diagonal(p: Primitive, start: int, end: int, resolution: float) -> Primitive:
    """Reflect about the 45° diagonal: (x, y, θ) -> (y, x, π/2 - θ)."""
    s = np.column_stack((p.samples[:, 1], p.samples[:, 0], math.pi / 2 - p.samples[:, 2]))
    kind = {"arc_left": "arc_right", "arc_right": "arc_left"}[p.kind]
    return _build(kind, start, end, p.dy, p.dx, p.length, p.cost, s, resolution)


def _rotate(p: Primitive, quarters: int, resolution: float) -> Primitive:
    """Rotate a primitive by ``quarters`` x 90° about its start point."""
    x, y, th = p.samples[:, 0], p.samples[:, 1], p.samples[:, 2]
    for _ in range(quarters % 4):
        x, y = -y, x
    s = np.column_stack((x, y, th + quarters * (math.pi / 2)))
    dx, dy = _rotate_offset(p.dx, p.dy, quarters)
    return _build(
        p.kind,
        (p.start_heading + 4 * quarters) % NUM_HEADINGS,
        (p.end_heading + 4 * quarters) % NUM_HEADINGS,
        dx,
        dy,
        p.length,
        p.cost,
        s,
        resolution,
    )


def generate_primitives(
    resolution: float = 0.25,
    turning_radius: float = 0.5,
    v_max: float = 1.0,
    omega_max: float = 2.0,
    reverse: bool = False,
    long_length: float = 1.0,
    sample_step: float = 0.05,
    reverse_penalty: float = 2.0,
) -> PrimitiveSet:
    """Generate the primitive set with OMPL's Dubins state space.

    ``resolution`` is the cell size (m), ``turning_radius`` r_min (m), ``v_max`` (m/s) and
    ``omega_max`` (rad/s) set the costs, ``reverse`` adds backward straights costed
    ``reverse_penalty`` times their forward time, ``long_length`` (m) sets the long straight and
    ``sample_step`` (m) the maximum spacing of samples.  Raises ``PrimitiveError`` on invalid
    parameters or when no loop-free arc fits the search box.
    """
    params = {
        "resolution": resolution,
        "turning_radius": turning_radius,
        "v_max": v_max,
        "omega_max": omega_max,
        "long_length": long_length,
        "sample_step": sample_step,
        "reverse_penalty": reverse_penalty,
    }
    for name, value in params.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise PrimitiveError(f"generate_primitives: {name} must be a finite number > 0, got {value!r}")
    resolution, turning_radius = float(resolution), float(turning_radius)
    v_max, omega_max = float(v_max), float(omega_max)

    # Imported here so loading shipped files does not need OMPL's native library.
    from ompl import base as ob

    space = ob.DubinsStateSpace(turning_radius)
    arc_speed = min(v_max, omega_max * turning_radius)

    def arc(start: int, end: int, kind: str) -> Primitive:
        dx, dy, length, samples = _search_arc(space, start, end, resolution, turning_radius, sample_step)
        return _build(kind, start, end, dx, dy, length, length / arc_speed, samples, resolution)

    # Loop-free arcs of headings 0..3: four are searched, the other four are their mirror images,
    # which keeps the set symmetric about the x axis and the diagonal as well.
    arc_l0 = arc(0, 1, "arc_left")
    arc_l1 = arc(1, 2, "arc_left")
    arc_r1 = arc(1, 0, "arc_right")
    arc_l2 = arc(2, 3, "arc_left")
    arcs = {
        0: (arc_l0, _mirror_x(arc_l0, 0, 15, resolution)),
        1: (arc_l1, arc_r1),
        2: (arc_l2, _mirror_diagonal(arc_l2, 2, 1, resolution)),
        3: (_mirror_diagonal(arc_r1, 3, 4, resolution), _mirror_diagonal(arc_l1, 3, 2, resolution)),
    }

    base: list[Primitive] = []
    for k in range(4):
        th = _ANGLES[k]
        vx, vy = _BASE_VECTORS[k]
        norm = math.hypot(vx, vy) * resolution
        multiple = max(2, math.floor(long_length / norm + 0.5))
        straight_len = norm
        long_len = multiple * norm
        base.append(
            _build("straight", k, k, vx, vy, straight_len, straight_len / v_max,
                   _line_samples(th, vx * resolution, vy * resolution, sample_step), resolution)
        )
        base.append(
            _build("long_straight", k, k, multiple * vx, multiple * vy, long_len, long_len / v_max,
                   _line_samples(th, multiple * vx * resolution, multiple * vy * resolution, sample_step),
                   resolution)
        )
        base.extend(arcs[k])
        for kind, end in (("turn_left", (k + 1) % NUM_HEADINGS), ("turn_right", (k - 1) % NUM_HEADINGS)):
            dth = _heading_delta(k, end)
            base.append(_build(kind, k, end, 0, 0, 0.0, abs(dth) / omega_max, _turn_samples(th, dth), resolution))
        if reverse:
            base.append(
                _build("reverse", k, k, -vx, -vy, straight_len, reverse_penalty * straight_len / v_max,
                       _line_samples(th, -vx * resolution, -vy * resolution, sample_step), resolution)
            )

    by_heading: dict[int, list[Primitive]] = {}
    for quarter in range(4):
        for p in base:
            q = p if quarter == 0 else _rotate(p, quarter, resolution)
            by_heading.setdefault(q.start_heading, []).append(q)
    ordered = [p for k in range(NUM_HEADINGS) for p in by_heading[k]]
    prims = tuple(replace(p, id=i) for i, p in enumerate(ordered))
    return PrimitiveSet(
        resolution=resolution,
        turning_radius=turning_radius,
        v_max=v_max,
        omega_max=omega_max,
        reverse=bool(reverse),
        primitives=prims,
    )


# --------------------------------------------------------------------------- file I/O


def _serialize(pset: PrimitiveSet) -> str:
    """The canonical file text: fixed key order, one primitive per line, ``\\n`` line ends."""
    header = {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "resolution": pset.resolution,
        "turning_radius": pset.turning_radius,
        "v_max": pset.v_max,
        "omega_max": pset.omega_max,
        "reverse": pset.reverse,
        "num_headings": NUM_HEADINGS,
        "heading_angles": list(_ANGLES),
    }
    lines = ["{"]
    lines += [f"  {json.dumps(key)}: {json.dumps(value)}," for key, value in header.items()]
    lines.append('  "primitives": [')
    rows = []
    for p in pset.primitives:
        obj = {
            "id": p.id,
            "start_heading": p.start_heading,
            "end_heading": p.end_heading,
            "kind": p.kind,
            "dx": p.dx,
            "dy": p.dy,
            "length": p.length,
            "cost": p.cost,
            "turning": p.turning,
            "samples": (np.round(p.samples, _SAMPLE_DECIMALS) + 0.0).tolist(),
        }
        rows.append("    " + json.dumps(obj, separators=(",", ":"), allow_nan=False))
    lines.append(",\n".join(rows))
    lines.append("  ]")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _atomic_write(path: Path, text: str) -> None:
    # Write-then-rename so concurrent readers (several robots sharing a cache) never see half a file.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(text.encode("utf-8"))
        # mkstemp creates 0600; data and cache files are meant to be world readable.
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def save_primitives(pset: PrimitiveSet, path: str | os.PathLike[str]) -> None:
    """Write ``pset`` to ``path`` in the JSON format described in the module docstring."""
    _atomic_write(Path(path), _serialize(pset))


class _Reader:
    """Typed access to the parsed JSON with errors that name the file and the offending key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, problem: str) -> PrimitiveError:
        return PrimitiveError(f"{self.source}: {where}: {problem}" if where else f"{self.source}: {problem}")

    def get(self, obj: dict[str, Any], key: str, where: str) -> Any:
        if key not in obj:
            raise self.fail(where or "top level", f"missing key {key!r}")
        return obj[key]

    @staticmethod
    def _type_name(value: Any) -> str:
        return type(value).__name__

    def number(self, obj: dict[str, Any], key: str, where: str, *, positive: bool = False,
               non_negative: bool = False) -> float:
        value = self.get(obj, key, where)
        path = f"{where}.{key}" if where else key
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(path, f"expected a number, got {self._type_name(value)}")
        if not math.isfinite(value):
            raise self.fail(path, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(path, f"must be > 0, got {value!r}")
        if non_negative and value < 0:
            raise self.fail(path, f"must be >= 0, got {value!r}")
        return float(value)

    def integer(self, obj: dict[str, Any], key: str, where: str) -> int:
        value = self.get(obj, key, where)
        path = f"{where}.{key}" if where else key
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, f"expected an integer, got {self._type_name(value)}")
        return value

    def boolean(self, obj: dict[str, Any], key: str, where: str) -> bool:
        value = self.get(obj, key, where)
        path = f"{where}.{key}" if where else key
        if not isinstance(value, bool):
            raise self.fail(path, f"expected true or false, got {self._type_name(value)}")
        return value


def _expected_end(kind: str, start: int) -> int:
    step = {"arc_left": 1, "turn_left": 1, "arc_right": -1, "turn_right": -1}.get(kind, 0)
    return (start + step) % NUM_HEADINGS


def _parse(data: Any, source: str) -> PrimitiveSet:
    r = _Reader(source)
    if not isinstance(data, dict):
        raise r.fail("", f"top level must be a JSON object, got {type(data).__name__}")
    fmt = r.get(data, "format", "")
    if fmt != FORMAT_TAG:
        raise r.fail("format", f"expected {FORMAT_TAG!r}, got {fmt!r}")
    version = r.integer(data, "version", "")
    if version != FORMAT_VERSION:
        raise r.fail("version", f"unsupported version {version}; this reader understands {FORMAT_VERSION}")
    resolution = r.number(data, "resolution", "", positive=True)
    turning_radius = r.number(data, "turning_radius", "", positive=True)
    v_max = r.number(data, "v_max", "", positive=True)
    omega_max = r.number(data, "omega_max", "", positive=True)
    reverse = r.boolean(data, "reverse", "")
    num_headings = r.integer(data, "num_headings", "")
    if num_headings != NUM_HEADINGS:
        raise r.fail("num_headings", f"expected {NUM_HEADINGS}, got {num_headings}")
    angles = r.get(data, "heading_angles", "")
    if (
        not isinstance(angles, list)
        or len(angles) != NUM_HEADINGS
        or any(isinstance(a, bool) or not isinstance(a, (int, float)) for a in angles)
    ):
        raise r.fail("heading_angles", f"expected a list of {NUM_HEADINGS} numbers")
    if any(abs(a - b) > 1e-9 for a, b in zip(angles, _ANGLES)):
        raise r.fail("heading_angles", "do not match the lattice-aligned headings of this version")
    raw_prims = r.get(data, "primitives", "")
    if not isinstance(raw_prims, list):
        raise r.fail("primitives", f"expected a list, got {type(raw_prims).__name__}")

    prims = []
    for i, obj in enumerate(raw_prims):
        where = f"primitives[{i}]"
        if not isinstance(obj, dict):
            raise r.fail(where, f"expected an object, got {type(obj).__name__}")
        pid = r.integer(obj, "id", where)
        if pid != i:
            raise r.fail(f"{where}.id", f"expected {i} (ids must equal list indices), got {pid}")
        start = r.integer(obj, "start_heading", where)
        end = r.integer(obj, "end_heading", where)
        for key, value in (("start_heading", start), ("end_heading", end)):
            if not 0 <= value < NUM_HEADINGS:
                raise r.fail(f"{where}.{key}", f"must be in 0..{NUM_HEADINGS - 1}, got {value}")
        kind = r.get(obj, "kind", where)
        if kind not in KINDS:
            raise r.fail(f"{where}.kind", f"unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
        if kind == "reverse" and not reverse:
            raise r.fail(f"{where}.kind", "reverse primitive in a file whose 'reverse' is false")
        if end != _expected_end(kind, start):
            raise r.fail(f"{where}.end_heading", f"{kind} from heading {start} must end at heading "
                                                 f"{_expected_end(kind, start)}, got {end}")
        dx = r.integer(obj, "dx", where)
        dy = r.integer(obj, "dy", where)
        length = r.number(obj, "length", where, non_negative=True)
        cost = r.number(obj, "cost", where, non_negative=True)
        turning = r.number(obj, "turning", where)
        if kind.startswith("turn_") and (dx, dy, length) != (0, 0, 0.0):
            raise r.fail(where, f"{kind} must have dx = dy = 0 and length 0")
        samples = r.get(obj, "samples", where)
        if (
            not isinstance(samples, list)
            or len(samples) < 2
            or any(
                not isinstance(row, list)
                or len(row) != 3
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in row)
                for row in samples
            )
        ):
            raise r.fail(f"{where}.samples", "expected a list of at least 2 [x, y, theta] number triples")
        arr = np.array(samples, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise r.fail(f"{where}.samples", "contains a non-finite number")
        first, last = arr[0], arr[-1]
        if max(abs(first[0]), abs(first[1]), abs(first[2] - _ANGLES[start])) > _ENDPOINT_TOL:
            raise r.fail(f"{where}.samples", f"first sample {first.tolist()} is not (0, 0, heading {start} angle)")
        if max(abs(last[0] - dx * resolution), abs(last[1] - dy * resolution)) > _ENDPOINT_TOL:
            raise r.fail(f"{where}.samples", f"last sample {last[:2].tolist()} is not the end cell "
                                             f"(dx, dy) = ({dx}, {dy}) x {resolution}")
        if abs(_wrap(last[2] - _ANGLES[end])) > _ENDPOINT_TOL:
            raise r.fail(f"{where}.samples", f"last sample heading {last[2]} is not heading {end}'s angle")
        prims.append(
            Primitive(
                id=pid,
                start_heading=start,
                end_heading=end,
                kind=kind,
                dx=dx,
                dy=dy,
                length=length,
                cost=cost,
                turning=turning,
                samples=_finalize_samples(arr, start, end, dx, dy, resolution),
            )
        )
    try:
        return PrimitiveSet(
            resolution=resolution,
            turning_radius=turning_radius,
            v_max=v_max,
            omega_max=omega_max,
            reverse=reverse,
            primitives=tuple(prims),
        )
    except PrimitiveError as exc:
        raise r.fail("primitives", str(exc)) from exc


def load_primitives(path: str | os.PathLike[str]) -> PrimitiveSet:
    """Read and validate a primitive file; raise ``PrimitiveError`` naming the file and the problem."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PrimitiveError(f"{source}: cannot read primitive file: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PrimitiveError(f"{source}: not valid JSON: {exc}") from exc
    return _parse(data, source)


# --------------------------------------------------------------------------- lookup & cache


def _data_file_name(resolution: float, turning_radius: float) -> str:
    return f"primitives_res{resolution:g}_r{turning_radius:g}.json"


def _cache_dir() -> Path:
    env = os.environ.get("VORONAV_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "voronav"


def _matches(pset: PrimitiveSet, resolution: float, turning_radius: float, v_max: float,
             omega_max: float, reverse: bool) -> bool:
    def close(a: float, b: float) -> bool:
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)

    return (
        close(pset.resolution, resolution)
        and close(pset.turning_radius, turning_radius)
        and close(pset.v_max, v_max)
        and close(pset.omega_max, omega_max)
        and pset.reverse == bool(reverse)
    )


@lru_cache(maxsize=16)
def primitive_set(
    resolution: float = 0.25,
    turning_radius: float = 0.5,
    v_max: float = 1.0,
    omega_max: float = 2.0,
    reverse: bool = False,
) -> PrimitiveSet:
    """Return the primitive set for these parameters (memoised; the result is immutable).

    Uses the data file shipped in ``agent/data`` when one matches, else a file in the cache
    directory (``$VORONAV_CACHE`` or ``~/.cache/voronav``), else generates the set and tries to
    cache it.  Other generator options take their defaults.
    """
    args = (resolution, turning_radius, v_max, omega_max, reverse)
    shipped = _DATA_DIR / _data_file_name(resolution, turning_radius)
    if shipped.is_file():
        pset = load_primitives(shipped)
        if _matches(pset, *args):
            return pset
    cached = _cache_dir() / (
        f"primitives_res{resolution!r}_r{turning_radius!r}_v{v_max!r}_w{omega_max!r}"
        f"_{'rev' if reverse else 'fwd'}_g{_GENERATOR_REVISION}.json"
    )
    if cached.is_file():
        try:
            pset = load_primitives(cached)
            if _matches(pset, *args):
                return pset
        except PrimitiveError:
            pass  # a corrupt or stale cache entry is simply regenerated and overwritten
    pset = generate_primitives(resolution, turning_radius, v_max, omega_max, reverse)
    try:
        save_primitives(pset, cached)
    except OSError:
        pass  # the cache is an optimisation; a read-only home must not break planning
    return pset


def write_default_data(directory: str | os.PathLike[str] | None = None) -> list[Path]:
    """Regenerate the shipped data files (``DEFAULT_DATA_FILES``) into ``directory``.

    ``directory`` defaults to ``agent/data``.  Returns the paths written.
    """
    out_dir = Path(directory) if directory is not None else _DATA_DIR
    written = []
    for resolution, turning_radius in DEFAULT_DATA_FILES:
        pset = generate_primitives(resolution=resolution, turning_radius=turning_radius,
                                   v_max=1.0, omega_max=2.0, reverse=False)
        path = out_dir / _data_file_name(resolution, turning_radius)
        save_primitives(pset, path)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m agent.primitives --resolution R --turning-radius r [--reverse] -o FILE``.

    ``--write-default`` regenerates the shipped data files instead.
    """
    parser = argparse.ArgumentParser(prog="python -m agent.primitives", description=main.__doc__)
    parser.add_argument("--resolution", type=float, default=0.25, help="lattice cell size in m")
    parser.add_argument("--turning-radius", type=float, default=0.5, help="minimum turning radius in m")
    parser.add_argument("--v-max", type=float, default=1.0, help="maximum speed in m/s")
    parser.add_argument("--omega-max", type=float, default=2.0, help="maximum turn rate in rad/s")
    parser.add_argument("--reverse", action="store_true", help="include reverse primitives")
    parser.add_argument("--long-length", type=float, default=1.0, help="target long straight length in m")
    parser.add_argument("--sample-step", type=float, default=0.05, help="maximum sample spacing in m")
    parser.add_argument("-o", "--output", help="file to write")
    parser.add_argument("--write-default", action="store_true", help="regenerate agent/data/*.json")
    args = parser.parse_args(argv)
    try:
        if args.write_default:
            for path in write_default_data():
                print(path)
            return 0
        if not args.output:
            parser.error("-o/--output is required unless --write-default is given")
        pset = generate_primitives(
            resolution=args.resolution,
            turning_radius=args.turning_radius,
            v_max=args.v_max,
            omega_max=args.omega_max,
            reverse=args.reverse,
            long_length=args.long_length,
            sample_step=args.sample_step,
        )
        save_primitives(pset, args.output)
    except PrimitiveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{args.output}: {len(pset.primitives)} primitives, digest {pset.digest()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
