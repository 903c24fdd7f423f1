import pytest

from workbench.sim.scenarios import parse_scenario


@pytest.mark.parametrize(
    ("name", "n_rocks", "motion", "perturbed"),
    [
        ("empty", 0, "parked", False),
        ("rocks-1", 1, "parked", False),
        ("rocks-7", 7, "parked", False),
        ("sweep", 5, "sweep", False),
        ("sweep-2", 2, "sweep", False),
        ("strike-cycle", 3, "strike-cycle", False),
        ("strike-cycle-5", 5, "strike-cycle", False),
        ("calibration", 3, "sweep", True),
    ],
)
def test_parse(name, n_rocks, motion, perturbed):
    s = parse_scenario(name)
    assert (s.n_rocks, s.motion, s.perturbed) == (n_rocks, motion, perturbed)


@pytest.mark.parametrize("name", ["rocks", "rocks-x", "walk", ""])
def test_unknown_names_list_the_valid_ones(name):
    with pytest.raises(ValueError, match="rocks-N"):
        parse_scenario(name)


def test_too_many_rocks():
    with pytest.raises(ValueError, match="between 0 and 12 rocks"):
        parse_scenario("rocks-40")


@pytest.mark.parametrize(
    ("name", "base", "n_rocks", "family"),
    [
        ("rocks-7", "rocks-7", 7, "rounded"),
        ("rocks-7:blocky", "rocks-7", 7, "blocky"),
        ("sweep-5:slab", "sweep-5", 5, "slab"),
        ("sweep:rounded", "sweep", 5, "rounded"),
        ("strike-cycle:blocky", "strike-cycle", 3, "blocky"),
        ("calibration:slab", "calibration", 3, "slab"),
    ],
)
def test_a_family_suffix_picks_the_rocks_shapes(name, base, n_rocks, family):
    s = parse_scenario(name)
    assert (s.name, s.n_rocks, s.rock_family) == (base, n_rocks, family)
    assert s.label == (base if family == "rounded" else f"{base}:{family}")
    assert parse_scenario(s.label) == s


@pytest.mark.parametrize("name", ["rocks-7:granite", "sweep-5:", "rocks-3:Blocky"])
def test_unknown_families_list_the_valid_ones(name):
    with pytest.raises(ValueError, match=r"unknown rock family .*; valid: rounded, blocky, slab"):
        parse_scenario(name)


def test_a_suffix_does_not_rescue_an_unknown_scenario():
    with pytest.raises(ValueError, match="unknown scenario 'walk:blocky'"):
        parse_scenario("walk:blocky")
