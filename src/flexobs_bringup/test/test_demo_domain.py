"""The demo's domain isolation (issue #14.7): a private random ROS_DOMAIN_ID unless given."""
import pytest

from flexobs_bringup.processes import PRIVATE_DOMAINS, choose_domain


def test_explicit_option_wins_over_the_environment():
    assert choose_domain(7, {"ROS_DOMAIN_ID": "42"}) == (7, "--domain-id")


def test_the_callers_domain_is_joined_on_purpose():
    assert choose_domain(None, {"ROS_DOMAIN_ID": " 42 "}) == (42, "ROS_DOMAIN_ID")


def test_otherwise_a_private_domain_each_run():
    picks = {choose_domain(None, {})[0] for _ in range(200)}
    assert picks <= set(PRIVATE_DOMAINS) and 0 not in picks
    assert len(picks) > 50          # random: 200 draws from 133 values hit ~105 distinct
    assert choose_domain(None, {"ROS_DOMAIN_ID": ""})[1] == "private"


@pytest.mark.parametrize("arg, env, msg", [
    (233, {}, "--domain-id must be in 0..232"),
    (-1, {}, "--domain-id must be in 0..232"),
    (None, {"ROS_DOMAIN_ID": "abc"}, "ROS_DOMAIN_ID must be an integer"),
    (None, {"ROS_DOMAIN_ID": "300"}, "ROS_DOMAIN_ID must be in 0..232"),
])
def test_bad_domains_are_named(arg, env, msg):
    with pytest.raises(ValueError, match=msg):
        choose_domain(arg, env)
