"""Policy: defaults, limits, profiles (the bundled profiles.yaml and a user's file)."""
import pytest

from clp_klipper.control.policy import Policy, load_profiles
from clp_klipper.errors import ClpError


def test_defaults_are_the_papers():
    p = Policy()
    assert (p.threshold, p.flow, p.speed, p.max_passes) == (3, 0.2, 0.6, 2)
    assert p.escalation in ("continue", "notify", "pause") and not p.shadow
    # beyond the paper: local ironing where it seals as well; the paper's profile irons whole layers
    assert p.correction == "auto" and Policy.from_profile("paper").correction == "whole"


@pytest.mark.parametrize("bad", [
    {"threshold": 0}, {"threshold": 2.5}, {"flow": 0}, {"flow": 1.5}, {"speed": "fast"}, {"max_passes": 9},
    {"escalation": "panic"}, {"correction": "all"}, {"settle_s": -1}, {"capture_timeout_s": 0}, {"shadow": "maybe"},
    {"no_such_option": 1}, {"detect": "auto"}, {"detect": {"no_such_detect_key": 1}}, {"detect": {"mode": "magic"}},
    {"threshold": True},
])
def test_bad_values_are_one_line_errors(bad):
    with pytest.raises(ClpError) as exc:
        Policy.from_dict(bad)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("policy:")


def test_from_dict_keeps_base_and_coerces():
    p = Policy.from_dict({"threshold": "4", "shadow": "yes", "detect": {"mode": "fixed", "threshold": 80}})
    assert p.threshold == 4 and p.shadow is True
    assert p.detect_settings().mode == "fixed" and p.detect_settings().threshold == 80
    q = Policy.from_dict({"max_passes": 1}, base=p)
    assert (q.threshold, q.max_passes, q.detect["mode"]) == (4, 1, "fixed")
    assert p.max_passes == 2  # the base is not changed


def test_every_bundled_profile_loads():
    names = set(load_profiles())
    assert {"paper", "filaflex60a", "tpu95a", "dark-tpu"} <= names
    for name in names:
        p = Policy.from_profile(name)
        assert p.profile == name
        p.detect_settings()


def test_profile_with_overrides_and_unknown_profile(tmp_path):
    p = Policy.from_profile("tpu95a", {"threshold": 7})
    assert p.threshold == 7 and p.profile == "tpu95a"
    with pytest.raises(ClpError, match="no profile"):
        Policy.from_profile("pla")
    f = tmp_path / "mine.yaml"
    f.write_text("profiles:\n  mine:\n    threshold: 5\n    escalation: pause\n")
    assert Policy.from_profile("mine", path=f).escalation == "pause"
    f.write_text("profiles:\n  mine:\n    threshold: -5\n")
    with pytest.raises(ClpError, match="threshold"):
        Policy.from_profile("mine", path=f)
    f.write_text("profiles: [1, 2\n")
    with pytest.raises(ClpError, match="YAML"):
        load_profiles(f)


def test_to_dict_round_trips():
    p = Policy.from_profile("dark-tpu", {"correction": "local"})
    d = p.to_dict()
    assert Policy.from_dict(d) == p
