from pathlib import Path

import pytest
import yaml

from sb3_guider.evaluation import load_protocol, protocol_from_dict
from sb3_guider.evaluation.seeds import EVALUATION_SEEDS, EVOLUTION_SEEDS, TRAINING_SEEDS
from tests.evaluation.helpers import tiny_protocol, tiny_protocol_dict

EVAL_DIR = Path(__file__).resolve().parents[2] / "zoo_configs" / "eval"


@pytest.mark.parametrize("name", ["maritime", "terrestrial", "quick"])
def test_shipped_protocols_load_and_follow_the_paper(name):
    protocol = load_protocol(EVAL_DIR / f"{name}.yml")
    seeds = [s for c in protocol.conditions for s in range(c.seed_start, c.seed_stop)]
    assert len(seeds) == len(set(seeds))  # no two conditions share a seed
    assert all(s in EVALUATION_SEEDS for s in seeds)
    if name != "quick":
        assert [c.robots for c in protocol.conditions] == list(range(3, 13))
        assert {(c.trials, c.max_steps, c.min_start_goal, c.obstacles) for c in protocol.conditions} == {(100, 360, 40.0, 6)}
        assert {c.vortices for c in protocol.conditions} == ({6} if name == "maritime" else {0})


def test_seed_ranges_are_disjoint():
    assert TRAINING_SEEDS.stop <= EVOLUTION_SEEDS.start and EVOLUTION_SEEDS.stop <= EVALUATION_SEEDS.start


def test_trials_override_uses_the_first_seeds():
    protocol = tiny_protocol().with_trials(5)
    assert list(protocol.conditions[0].seeds) == list(range(2_950_000, 2_950_005))
    with pytest.raises(ValueError, match="fewer than 101 seeds"):
        tiny_protocol().with_trials(101)


def write(tmp_path, data):
    path = tmp_path / "bad.yml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"colour": "red"}, r"bad\.yml: unknown key\(s\) \['colour'\]"),
        (
            {"conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_100], "robot": 3}]},
            r"condition 0 .*unknown key\(s\) \['robot'\]",
        ),
        ({"defaults": {"trials": 3, "obstacle": 1}}, r"defaults: unknown key\(s\) \['obstacle'\]"),
        ({"world": "moon"}, "world must be 'maritime' or 'terrestrial'"),
        ({"conditions": []}, "conditions must be a non-empty list"),
        ({"conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_100], "trials": -1}]}, "trials must be >= 1, got -1"),
        ({"conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_100], "trials": 0}]}, "trials must be >= 1, got 0"),
        ({"conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_002]}]}, r"holds 2 seeds, fewer than trials=3"),
        ({"conditions": [{"robots": 2, "seeds": [999_990, 1_000_100]}]}, "overlaps the training seeds"),
        ({"conditions": [{"robots": 2, "seeds": [1_500_000, 1_500_100]}]}, "overlaps the evolution seeds"),
        ({"conditions": [{"robots": 2}]}, r"missing key\(s\) \['seeds'\]"),
        ({"conditions": [{"robots": 2.5, "seeds": [2_950_000, 2_950_100]}]}, "robots must be an integer"),
        ({"rewards": "candy"}, "rewards: Unknown reward preset"),
        (
            {"conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_100]}, {"robots": 2, "seeds": [2_951_000, 2_951_100]}]},
            r"condition names must be unique, repeated: \['robots=2'\]",
        ),
        (
            {"world": "terrestrial"},  # the defaults ask for vortices
            r"condition 0 \('robots=2'\): impossible condition: n_vortices=2 requested for a world without currents",
        ),
        (
            {"conditions": [{"name": "packed", "robots": 2, "obstacles": 400, "seeds": [2_950_000, 2_950_100]}]},
            r"condition 0 \('packed'\): impossible condition: .*obstacle",
        ),
    ],
)
def test_bad_protocols_fail_at_load_with_the_file_and_condition_named(tmp_path, change, match):
    path = write(tmp_path, tiny_protocol_dict(**change))
    with pytest.raises(ValueError, match=match) as info:
        load_protocol(path)
    assert str(path) in str(info.value)


def test_invalid_yaml_and_non_mapping(tmp_path):
    path = tmp_path / "broken.yml"
    path.write_text("name: [unclosed\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_protocol(path)
    with pytest.raises(ValueError, match="expected a mapping"):
        protocol_from_dict(["a"], source="x.yml")
