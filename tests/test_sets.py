"""The evaluation sets (the policies issue, part 7: training, validation and test disjoint, named):
no two sets share a world, none reuses a retired seed range, each is buildable, and the bench flies a set
by name (a test set with a warning)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl.harness.bench import split_count
from sitl.harness.generate import format_spec, generate, parse_generate_spec
from sitl.harness.sets import RETIRED, SETS, world_set
from tests.conftest import REPO

DUALTRACK = str(Path(sys.executable).parent / "dualtrack")


def worlds(name: str) -> set[str]:
    """The canonical spec of every generated world of a set."""
    out = set()
    for spec in SETS[name].specs:
        text, count = split_count(spec)
        kind, params = parse_generate_spec(text)
        out |= {format_spec(kind, {**params, "seed": int(params["seed"]) + i}) for i in range(count)}
    return out


def test_the_sets_share_no_world_and_no_retired_seed():
    generated = [n for n, s in SETS.items() if s.specs]
    for a in generated:
        for b in generated:
            if a < b:
                assert not worlds(a) & worlds(b), (a, b)
        for first, last in SETS[a].seed_ranges():
            assert not any(first <= hi and lo <= last for lo, hi in RETIRED), a
    assert {s.role for s in SETS.values()} == {"validation", "test"}
    assert len(worlds("validation")) == len(worlds("test")) == 200 and len(worlds("test-clutter")) == 200
    assert len(worlds("validation-clutter")) == 200


def test_the_paper_missions_are_a_test_set_and_every_set_can_be_built():
    paper = world_set("paper")
    assert paper.role == "test" and len(paper.missions) == 6
    assert all((REPO / "missions" / m).is_file() for m in paper.missions)
    for name in ("validation", "validation-clutter", "validation-3d", "test", "test-clutter", "test-3d"):
        first = sorted(worlds(name))[0]
        kind, params = parse_generate_spec(first)
        assert generate(kind, params).obstacles  # a world with something in it
    with pytest.raises(ValueError, match="no set 'nope'"):
        world_set("nope")


def test_the_bench_refuses_an_unknown_set_and_warns_on_a_test_set(tmp_path):
    proc = subprocess.run([DUALTRACK, "bench", "--set", "nope"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no set 'nope'" in proc.stderr
    # a test set is announced as one as it is read (here the unknown set after it then stops the bench)
    proc = subprocess.run(
        [DUALTRACK, "bench", "--set", "paper", "--set", "nope"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert "--set paper: this is a test set: fly it once per release, and choose nothing on it" in proc.stderr
    proc = subprocess.run(
        [DUALTRACK, "bench", "--set", "validation", "--set", "nope"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and "test set" not in proc.stderr


@pytest.mark.parametrize("seed", [22000, 22001, 22002, 22003, 22004, 22005])
def test_a_structures_world_blocks_the_line_and_leaves_a_way_over_under_or_through(seed):
    """Each structure of a `structures` world stands across the line (the line at 2 m meets it) and spans
    the band and 4 m beyond, so it is not gone round; and it leaves a way: over or under a beam, through a
    window, under a bridge, with at least 0.45 m of clearance at the middle of the way."""
    from sitl.world import World

    mission = generate("structures", {"seed": seed})
    world = World.from_mission(mission)
    slabs = [o for o in mission.obstacles if o.kind == "box" and o.size[1] >= 1.0 and o.yaw_rad == 0.0]
    stations = sorted({round(o.center[0], 4) for o in slabs if o.size[1] > 8.0 or o.size[0] <= 0.2})
    assert stations and all(4.0 - 1e-9 <= x <= 16.0 + 1e-9 for x in stations)
    for x in stations:
        line = np.array([[x, 0.0, -2.0]])
        at = [o for o in slabs if abs(o.center[0] - x) < 1e-6]
        # the way: the best of over (0.6 m above the top), under (midway to the ground) and through (a window)
        candidates = []
        for east in np.linspace(-1.5, 1.5, 61):
            for up in np.linspace(0.5, 5.6, 103):
                candidates.append([x, east, -up])
        clearance = world.clearance(np.array(candidates))
        assert clearance.max() >= 0.45, (seed, x)
        assert world.clearance(line)[0] < 0.35 or any(o.size[1] < 8.0 for o in at), (seed, x)  # the line meets it
        assert max(o.size[1] for o in at) >= 8.0 or len(at) == 4  # spans the band (a window is four boxes)
