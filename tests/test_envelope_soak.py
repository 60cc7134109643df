"""A small soak of the brake guard's envelope (the full one: tests/benchmarks/envelope_soak.py, 200 worlds):
adversarial commands, full speed at the nearest obstacle and random ones, sent through the guard as a
policy's are, on generated worlds on the PX4-like (JSBSim) vehicle: no collision with the guard, and
collisions without it (so that the soak would fail if the envelope were removed)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.harness.adversary import AdversaryAgent, soak

WORLDS = "mixed:density=6"  # twice the bench's clutter: every run meets obstacles
SEEDS = range(9000, 9002)  # the soak's own range (neither the test nor the validation worlds)


@pytest.mark.parametrize("agent", ["push", "random"])
def test_adversarial_commands_through_the_guard_never_collide_on_jsbsim(agent):
    rows = soak(WORLDS, SEEDS, "jsbsim", [agent], 15.0, guard=True, log=lambda _: None)
    assert [r[2] for r in rows] == [False] * len(SEEDS)
    assert min(r[3] for r in rows) > 0.25
    assert max(r[4] for r in rows) > 0.05  # and the guard had work to do


def test_without_the_guard_the_same_commands_collide():
    rows = soak(WORLDS, SEEDS, "jsbsim", ["push"], 15.0, guard=False, log=lambda _: None)
    assert any(r[2] for r in rows)


def test_an_adversary_is_deterministic_and_refuses_an_unknown_mode():
    from policies.reference import Reference
    from sitl.harness.episode import fly
    from sitl.harness.generate import generate_mission

    mission = generate_mission(f"{WORLDS},seed=9000").model_copy(update={"timeout_s": 4.0})
    a = fly(mission, AdversaryAgent("random", seed=3), fdm="simple")
    b = fly(mission, AdversaryAgent("random", seed=3), fdm="simple")
    assert np.array_equal(a.positions_ned, b.positions_ned)
    assert Reference.from_mission(mission).length_m > 0
    with pytest.raises(ValueError, match="unknown adversary"):
        AdversaryAgent("polite")
