import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from depth_recipes.stats import holm, paired_comparison

scores = st.lists(st.floats(0.05, 5.0), min_size=2, max_size=8)


@given(st.lists(st.one_of(st.none(), st.floats(0, 1)), max_size=12))
def test_holm_never_lowers_a_p_value_and_keeps_their_order(pvalues):
    adjusted = holm(pvalues)
    assert [a is None for a in adjusted] == [p is None for p in pvalues]
    pairs = [(p, a) for p, a in zip(pvalues, adjusted, strict=True) if p is not None]
    for p, a in pairs:
        assert p <= a <= 1
    for p1, a1 in pairs:
        for p2, a2 in pairs:
            if p1 < p2:
                assert a1 <= a2


def test_holm_matches_a_hand_computed_example():
    assert holm([0.01, 0.04, 0.03, None]) == pytest.approx([0.03, 0.06, 0.06, None])
    with pytest.raises(ValueError, match="Invalid p-value"):
        holm([1.5])


@given(scores, st.data())
def test_swapping_method_and_baseline_negates_the_difference(a, data):
    b = data.draw(st.lists(st.floats(0.05, 5.0), min_size=len(a), max_size=len(a)))
    ab, ba = paired_comparison(a, b), paired_comparison(b, a)
    assert ab.mean_diff == pytest.approx(-ba.mean_diff)
    assert ab.ci_low == pytest.approx(-ba.ci_high) and ab.ci_high == pytest.approx(-ba.ci_low)
    assert ab.ci_low <= ab.mean_diff + 1e-12 and ab.mean_diff <= ab.ci_high + 1e-12
    if ab.p_t is not None:
        assert ab.p_t == pytest.approx(ba.p_t)


def test_paired_t_test_and_interval_against_scipy():
    from scipy import stats

    a, b = [0.30, 0.28, 0.33, 0.31, 0.29], [0.33, 0.30, 0.34, 0.35, 0.30]
    c = paired_comparison(a, b)
    assert c.p_t == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert c.p_wilcoxon == pytest.approx(0.0625)  # 5 pairs, all one sign: the smallest possible
    diff = np.subtract(a, b)
    assert c.effect_size == pytest.approx(diff.mean() / diff.std(ddof=1))
    assert c.excludes_zero() and c.change() == pytest.approx(100 * diff.mean() / np.mean(b))
    assert paired_comparison(a, b) == c  # seeded: the same interval every time


def test_pairs_follow_seed_keys_not_order():
    c = paired_comparison({3: 1.0, 1: 2.0, 2: 3.0}, {1: 2.5, 2: 3.5, 3: 1.5, 4: 9.0})
    assert c.n == 3 and c.mean_diff == pytest.approx(-0.5)
    with pytest.raises(ValueError, match="No seed in common"):
        paired_comparison({0: 1.0}, {1: 1.0})
    with pytest.raises(ValueError, match="Unpaired"):
        paired_comparison([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        paired_comparison([math.nan, 1.0], [1.0, 1.0])


def test_no_spread_gives_no_test_rather_than_p_zero():
    c = paired_comparison([0.3, 0.4, 0.5], [0.4, 0.5, 0.6])  # every seed exactly 0.1 better
    assert c.p_t is None and c.p_wilcoxon is None and c.effect_size is None
    assert c.ci_low == c.ci_high == pytest.approx(-0.1)
    same = paired_comparison([0.3, 0.3], [0.3, 0.3])
    assert same.p_t is None and same.mean_diff == 0


def test_percentage_metrics_change_in_points():
    c = paired_comparison([0.052, 0.050], [0.027, 0.029], metric="delta1")  # δ is stored as a fraction
    assert c.points and c.unit == "pp" and c.change() == pytest.approx(2.3)  # 2.7 % → 5.1 %: +2.3 points
    assert paired_comparison([5.2, 5.0], [2.7, 2.9], metric="abs_rel").change() == pytest.approx(100 * 2.3 / 2.8)


ROOT = Path(__file__).resolve().parents[1]


def compare_grids(capsys, *args: str) -> dict[str, str]:
    """examples/compare_grids.py's printed lines, by their "encoder, train → test" head."""
    argv = sys.argv
    sys.argv = ["compare_grids.py", *args]
    try:
        runpy.run_path(str(ROOT / "examples" / "compare_grids.py"), run_name="__main__")
    finally:
        sys.argv = argv
    return {line.split(":")[0]: line for line in capsys.readouterr().out.splitlines()}


def test_compare_grids_reproduces_the_results_page_from_the_archived_grid(capsys):
    # examples/compare_grids.py on the committed Tables 2-3 grid gives docs/results.md's numbers.
    grid = ROOT / "docs" / "grids" / "bench_tables23" / "results.csv"
    lines = compare_grids(capsys, f"{grid}:meta_init", f"{grid}:dsl_matched")
    assert "+12.4% [+0.8, +24.5], worse 4/5, p_t 0.14" in lines["resnet18, synthetic/hm3d → synthetic/nyu"]
    assert "80 % power at ±25.5%" in lines["resnet18, synthetic/hm3d → synthetic/nyu"]  # the page's "25–34 %"
    page = (ROOT / "docs" / "results.md").read_text()
    assert "+12.4 % [+0.8, +24.5]" in page and "25–34 % (against the matched DSL)" in page


def test_compare_grids_pairs_within_a_train_set_and_over_shared_seeds(capsys, tmp_path):
    # Table 1's grid trains on two sets: their rows of one seed must not overwrite each other.
    grid = tmp_path / "results.csv"
    rows = [("a", "replica", 0, 0.30), ("a", "replica", 1, 0.32), ("a", "hm3d", 0, 0.50),
            ("b", "replica", 0, 0.20), ("b", "replica", 1, 0.24), ("b", "hm3d", 0, 0.40), ("b", "hm3d", 1, 0.4)]
    grid.write_text("method,encoder,train,test,seed,abs_rel\n"
                    + "".join(f"{m},r18,{t},va,{s},{v}\n" for m, t, s, v in rows))
    lines = compare_grids(capsys, f"{grid}:a", f"{grid}:b")
    assert lines["r18, replica → va"].startswith("r18, replica → va: 0.310 ± 0.014 vs 0.220 ± 0.028; +40.9%")
    assert "0.500 vs 0.400; +25.0% (n=1), worse 1/1" in lines["r18, hm3d → va"]  # b's seed 1 unpaired
    grid.write_text(grid.read_text() + "a,r18,hm3d,va,0,0.6\n")
    with pytest.raises(SystemExit, match="two rows for r18, hm3d → va, seed 0"):
        compare_grids(capsys, f"{grid}:a", f"{grid}:b")


@pytest.mark.parametrize(("n", "power"), [(3, 0.8), (5, 0.8), (5, 0.5), (12, 0.9)])
def test_detectable_difference_is_detected_with_the_stated_power(n, power):
    # Simulate the paired t-test at the returned difference, with the observed spread as the truth.
    from scipy import stats

    c = paired_comparison(np.linspace(0.3, 0.4, n) ** 2, np.linspace(0.3, 0.4, n))
    shift = c.detectable(power)
    rng = np.random.default_rng(0)
    diffs = rng.normal(shift, c.spread, size=(20_000, n))
    hits = stats.ttest_1samp(diffs, 0.0, axis=1).pvalue < 0.05
    assert hits.mean() == pytest.approx(power, abs=0.015)


def test_detectable_difference_shrinks_with_seeds_and_needs_a_spread():
    spread = [0.01, -0.02, 0.03, 0.0, 0.015, -0.005]
    base = [0.3] * 6
    few, many = (paired_comparison(np.add(base[:k], spread[:k]), base[:k]) for k in (3, 6))
    assert few.spread == pytest.approx(np.std(spread[:3], ddof=1))
    assert many.detectable() / many.spread < few.detectable() / few.spread
    assert paired_comparison([0.3, 0.4], [0.4, 0.5]).detectable() is None  # no spread: no test
    with pytest.raises(ValueError, match="Invalid power"):
        few.detectable(power=0.04)
    with pytest.raises(ValueError, match="Invalid alpha"):
        few.detectable(alpha=1.0)
