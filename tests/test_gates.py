import pytest

from depth_recipes.gates import GATES, Gate, check_gates, constant_scores
from depth_recipes.recipes import create_recipe

TINY = {"model.encoder": "test_resnet", "data.size": [24, 24], "data.train": "synthetic/replica",
        "data.train_limit": 8, "data.test": ["synthetic/replica", "synthetic/nyu"], "data.test_limit": 6}


def test_gate_ratios_and_limits():
    assert GATES == {"cross": 0.85, "intra": 0.6}
    assert Gate("a", "cross", 0.34, 0.40).passed and not Gate("a", "cross", 0.35, 0.40).passed
    assert Gate("b", "intra", 0.24, 0.40).passed and not Gate("b", "intra", 0.25, 0.40).passed
    assert "FAILS" in str(Gate("b", "intra", 0.3, 0.4)) and "0.75 ×" in str(Gate("b", "intra", 0.3, 0.4))


def test_constant_scores_follow_each_protocol():
    config = create_recipe("supervised", overrides=TINY).config
    at_two, at_five = constant_scores(config, 2.0), constant_scores(config, 5.0)
    # zero-shot scores are median-scaled: any constant scores the same; intra-dataset ones are not
    assert at_two["synthetic/nyu"]["abs_rel"] == pytest.approx(at_five["synthetic/nyu"]["abs_rel"])
    assert at_two["synthetic/replica"]["abs_rel"] != pytest.approx(at_five["synthetic/replica"]["abs_rel"])
    median = constant_scores(config)  # the training median beats both on the intra-dataset set
    assert median["synthetic/replica"]["mae"] < min(at_two["synthetic/replica"]["mae"],
                                                    at_five["synthetic/replica"]["mae"])
    results = {test: {"abs_rel": 0.5 * m["abs_rel"]} for test, m in median.items()}
    gates = check_gates(config, results, median)
    assert [(g.test, g.protocol, g.passed) for g in gates] == [("synthetic/replica", "intra", True),
                                                               ("synthetic/nyu", "cross", True)]
    assert all(g.ratio == pytest.approx(0.5) for g in gates)
