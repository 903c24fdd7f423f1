"""Named simulator scenarios: which rocks, which motion, and whether the rig's calibration is perturbed."""

from __future__ import annotations

import re
from dataclasses import dataclass

from workbench.sim.rocks import ROCK_FAMILIES, check_rock_family

SCENARIO_HELP = (
    "empty | rocks-N (N rocks, hammer parked) | sweep[-N] (hammer sweeps over N rocks, default 5) | "
    "strike-cycle[-N] (reach-strike-return toward each of N rocks, default 3) | calibration (perturbed joint "
    "offsets, aux position and camera extrinsics, arm moving through varied poses over 3 rocks); "
    f"a suffix :FAMILY picks the rocks' shape family ({' | '.join(ROCK_FAMILIES)}; default rounded), e.g. "
    "rocks-7:blocky"
)


@dataclass(frozen=True)
class Scenario:
    name: str  # without the family suffix
    n_rocks: int
    motion: str  # "parked" | "sweep" | "strike-cycle"
    perturbed: bool = False  # calibration scene: the source reports nominal values, truth holds the real ones
    rock_family: str = "rounded"  # a key of workbench.sim.rocks.ROCK_FAMILIES

    @property
    def label(self) -> str:
        """The name with its family suffix, as it is written (none for rounded rocks)."""
        return self.name if self.rock_family == "rounded" else f"{self.name}:{self.rock_family}"


def parse_scenario(name: str) -> Scenario:
    """Scenario from its name (`rocks-7`, `sweep-5:slab`); an unknown name or family raises ValueError listing the
    valid ones."""
    base, suffix, family = name.partition(":")
    family = check_rock_family(family) if suffix else "rounded"
    if base == "empty":
        return Scenario(base, 0, "parked", rock_family=family)
    if base == "calibration":
        return Scenario(base, 3, "sweep", perturbed=True, rock_family=family)
    m = re.fullmatch(r"(rocks|sweep|strike-cycle)(?:-(\d+))?", base)
    if m is None or (m.group(1) == "rocks" and m.group(2) is None):
        raise ValueError(f"unknown scenario {name!r}; valid: {SCENARIO_HELP}")
    kind, count = m.group(1), m.group(2)
    default = {"sweep": 5, "strike-cycle": 3}
    n_rocks = int(count) if count is not None else default[kind]
    if not 0 <= n_rocks <= 12:
        raise ValueError(f"scenario {name!r}: between 0 and 12 rocks fit on the grate, got {n_rocks}")
    return Scenario(base, n_rocks, "parked" if kind == "rocks" else kind, rock_family=family)
