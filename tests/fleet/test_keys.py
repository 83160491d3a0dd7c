"""Site keys of a fleet (shared.wire.keys.Keys with `site`): the map keys are the site's, the
rest the robot's; every existing key is unchanged without a site."""

import pytest

from shared.wire.keys import Keys


def test_site_map_keys_and_robot_keys():
    k0, k1 = Keys("r0", "fl", "site"), Keys("r1", "fl", "site")
    for attr in Keys.SITE_KEYS:
        assert getattr(k0, attr) == getattr(k1, attr) == f"fl/site/{Keys.RELATIVE[attr]}"
    assert k0.sim_state == "fl/r0/sim/state" and k1.ctrl_goal == "fl/r1/ctrl/goal"
    assert k0.all_robots("sim/state") == "fl/*/sim/state"
    assert k0.robot_of("fl/r7/sim/state") == "r7" and k0.robot_of("other/r7/sim/state") is None
    assert k0.for_robot("r3").map_query == "fl/site/map/query"


def test_without_a_site_nothing_changes():
    assert Keys("r0").map_version == "splatpilot/r0/map/version"
    assert Keys("r0").as_dict() == Keys("r0", "splatpilot", None).as_dict()


@pytest.mark.parametrize("site", ["", "a/b", "*", "@x"])
def test_bad_sites_are_refused(site):
    with pytest.raises(ValueError):
        Keys("r0", "splatpilot", site)
    with pytest.raises(ValueError):
        Keys("r0").all_robots("not/a/key")
