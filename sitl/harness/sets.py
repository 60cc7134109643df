"""The evaluation sets, named and disjoint (docs/RESULTS.md, "Sets"): training, validation, test.

- **training**: the worlds `policies.training.envs` draws for itself (its own curriculum generators,
  seeded by `td3.seed` and `td3.seed + 7919 * step`; held-out evaluation during training on
  `td3.eval_seed`'s). It never flies a world of `sitl.harness.generate`, so no world below is trained on.
- **validation**: every choice (a parameter, a seed to ship, a layer to keep) is made here.
- **test**: fixed before a release is built, flown once per release, never used to choose anything. The
  six paper missions are test missions.

Each generated set is a list of `--generate` specs (`sitl.harness.bench`), so that
`dualtrack bench --set NAME` and `python -m sitl.harness.evaluate_worlds --set NAME` fly exactly it. The
seed ranges are new: the ranges flown while the earlier releases were chosen (`RETIRED`) are in no set.
"""

from __future__ import annotations

from dataclasses import dataclass

from sitl.harness.paper_worlds import PAPER_SCENARIOS

# Seeds of generated worlds that were flown while choices were made, before these sets existed (the switch's
# cone and horizon on 3000-3099, the governor's release on 6000-6099 and 7000-7099, the "test worlds"
# 1000-1049 at every stage): no set below may use them.
RETIRED = ((1000, 1049), (3000, 3099), (6000, 6099), (7000, 7099))

# The paper's clutter (docs/RESULTS.md, "The paper's clutter"): boxes and cylinders of 1.0-1.6 m.
PAPER_CLUTTER = "density=5.4,size_min=1.0,size_max=1.6"


@dataclass(frozen=True)
class WorldSet:
    """A named set: its role ("validation" or "test"), its `--generate` specs (each with count=N, seeds
    seed .. seed + N - 1) and, for the paper's missions, mission file names instead."""

    name: str
    role: str
    specs: tuple[str, ...] = ()
    missions: tuple[str, ...] = ()
    description: str = ""

    def seed_ranges(self) -> list[tuple[int, int]]:
        """The generator seeds the set's specs draw, as inclusive (first, last) ranges."""
        ranges = []
        for spec in self.specs:
            params = dict(item.split("=") for item in spec.split(":", 1)[1].split(","))
            first = int(params["seed"])
            ranges.append((first, first + int(params["count"]) - 1))
        return ranges


SETS: dict[str, WorldSet] = {
    s.name: s
    for s in (
        WorldSet(
            "validation",
            "validation",
            ("forest:seed=20000,count=100", "mixed:seed=20000,count=100"),
            description="100 forests and 100 mixed worlds at the generators' default densities",
        ),
        WorldSet(
            "validation-clutter",
            "validation",
            (f"mixed:seed=21000,count=200,{PAPER_CLUTTER}",),
            description="200 mixed worlds at the paper's clutter (issue 20's measure)",
        ),
        WorldSet(
            "validation-3d",
            "validation",
            ("structures:seed=22000,count=100",),
            description="100 lines with beams, windows and low bridges across them (issue 21)",
        ),
        WorldSet(
            "test",
            "test",
            ("forest:seed=30000,count=100", "mixed:seed=30000,count=100"),
            description="100 forests and 100 mixed worlds at the generators' default densities",
        ),
        WorldSet(
            "test-clutter",
            "test",
            (f"mixed:seed=31000,count=200,{PAPER_CLUTTER}",),
            description="200 mixed worlds at the paper's clutter (issue 20's measure)",
        ),
        WorldSet(
            "test-3d",
            "test",
            ("structures:seed=32000,count=100",),
            description="100 lines with beams, windows and low bridges across them (issue 21)",
        ),
        WorldSet(
            "paper",
            "test",
            missions=tuple(f"{name}.yaml" for name in PAPER_SCENARIOS),
            description="the paper's six missions (missions/)",
        ),
    )
}

TEST_SET_WARNING = "this is a test set: fly it once per release, and choose nothing on it (docs/RESULTS.md, 'Sets')"


def world_set(name: str) -> WorldSet:
    """The set `name`; ValueError naming the sets when there is none of that name."""
    try:
        return SETS[name]
    except KeyError:
        raise ValueError(f"no set {name!r}; the sets are {', '.join(SETS)}") from None
