"""Key expressions: exact layout, and names that could leak into other arms' keys are refused."""

import pytest

from shared import keys


def test_layout() -> None:
    assert keys.motion("left") == "nima/left/motion"
    assert keys.impedance("left") == "nima/left/impedance"
    assert keys.force("left") == "nima/left/force"
    assert keys.status("left", "leader") == "nima/left/status/leader"
    assert keys.status("left", "follower") == "nima/left/status/follower"
    assert keys.every_status("left") == "nima/left/status/*"
    assert keys.alive("left", "leader") == "nima/left/alive/leader"
    assert keys.alive("left", "follower") == "nima/left/alive/follower"
    assert keys.ESTOP == "nima/estop"
    assert keys.ROLES == ("leader", "follower")


def test_keys_of_one_arm_are_distinct_and_differ_between_arms() -> None:
    def all_keys(arm: str) -> list[str]:
        per_arm = [keys.motion, keys.impedance, keys.force]
        return [f(arm) for f in per_arm] + [k(arm, r) for r in keys.ROLES for k in (keys.alive, keys.status)]

    a, b = all_keys("psm1"), all_keys("psm2")
    assert len(set(a)) == len(a)
    assert not set(a) & set(b)
    assert keys.ESTOP not in a


@pytest.mark.parametrize("arm", ["left", "psm1", "arm-2", "a_b", "0", "x"])
def test_valid_arm_names(arm: str) -> None:
    assert keys.motion(arm).split("/")[1] == arm


@pytest.mark.parametrize(
    "arm",
    ["", "Left", "a/b", "a*", "**", "$x", "a#", "a?", "a b", "é", "left\n", "/", None, 3, b"left"],
)
@pytest.mark.parametrize(
    "make",
    [keys.motion, keys.impedance, keys.force, keys.every_status, lambda arm: keys.alive(arm, "leader"),
     lambda arm: keys.status(arm, "follower")],
)
def test_invalid_arm_names_raise(make, arm) -> None:
    with pytest.raises(ValueError, match="arm"):
        make(arm)


@pytest.mark.parametrize("role", ["", "Leader", "boss", "leader/x", "*", None])
def test_invalid_roles_raise(role) -> None:
    with pytest.raises(ValueError, match="role"):
        keys.alive("left", role)
    with pytest.raises(ValueError, match="role"):
        keys.status("left", role)
