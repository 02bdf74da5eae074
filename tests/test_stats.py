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
    # examples/compare_grids.py on the committed Tables 2-3 grid gives docs/results.md's numbers:
    # the paired-t interval, the seeds where +Meta is worse and the power column.
    import re

    grid = ROOT / "docs" / "grids" / "bench_tables23" / "results.csv"
    page = (ROOT / "docs" / "results.md").read_text()
    for baseline in ("dsl", "dsl_matched"):
        lines = compare_grids(capsys, f"{grid}:meta_init", f"{grid}:{baseline}")
        for test in ("va", "nyu", "replica"):
            line = lines[f"resnet18, synthetic/hm3d → synthetic/{test}"]
            delta, worse, p_t, power = re.search(
                r"; ([+-][\d.]+% \[[+-][\d.]+, [+-][\d.]+\])\*?, worse (\d+/\d+), p_t ([\d.]+), .*power at ±([\d.]+)%",
                line).groups()
            shown = delta.replace("%", " %").replace("-", "−")
            assert f"{shown} | {worse}, {p_t}" in page or f"{shown}\\* | {worse}, {p_t}" in page, line
            if baseline == "dsl":
                assert f"{shown} | ±{power} %" in page, line  # "What the intervals say": its power column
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


# ---- the reported interval, the sign-flip test and the verdict words ---------------------------
@given(st.lists(st.floats(-1.0, 1.0, allow_subnormal=False), min_size=2, max_size=20),
       st.sampled_from([0.8, 0.9, 0.95, 0.99]))
def test_the_interval_is_the_paired_t_interval_of_the_mean_difference(diffs, confidence):
    from scipy import stats

    base = np.linspace(1.0, 2.0, len(diffs))
    c = paired_comparison(base + np.asarray(diffs), base, confidence=confidence)
    if c.p_t is None:  # no spread: the interval is the one difference
        assert c.ci_low == c.ci_high == pytest.approx(c.mean_diff)
        return
    diff = (base + np.asarray(diffs)) - base
    low, high = stats.t.interval(confidence, len(diff) - 1, loc=diff.mean(), scale=stats.sem(diff))
    assert (c.ci_low, c.ci_high) == pytest.approx((low, high), rel=1e-9, abs=1e-12)
    expected = stats.ttest_rel(base + np.asarray(diffs), base).confidence_interval(confidence)
    assert (c.ci_low, c.ci_high) == pytest.approx((expected.low, expected.high), rel=1e-9, abs=1e-12)
    if confidence == 0.95 and abs(c.p_t - 0.05) > 1e-9:  # the interval and the test agree
        assert c.excludes_zero() == (c.p_t < 0.05)


def brute_force_sign_flip(diff: np.ndarray) -> float:
    import itertools

    observed = abs(diff.sum())
    flips = [abs(sum(s * d for s, d in zip(signs, diff, strict=True)))
             for signs in itertools.product((1.0, -1.0), repeat=len(diff))]
    return sum(f >= observed - 1e-12 * max(1.0, observed) for f in flips) / len(flips)


@given(st.lists(st.floats(-1.0, 1.0, allow_subnormal=False), min_size=2, max_size=9))
def test_the_sign_flip_p_is_an_exact_enumeration_for_small_n(diffs):
    base = np.full(len(diffs), 3.0)
    c = paired_comparison(base + np.asarray(diffs), base)
    if c.p_t is None:
        assert c.p_perm is None
        return
    assert c.p_perm == pytest.approx(brute_force_sign_flip((base + np.asarray(diffs)) - base))


def test_the_sign_flip_p_at_five_pairs_cannot_go_below_one_in_sixteen():
    c = paired_comparison([0.30, 0.28, 0.33, 0.31, 0.29], [0.33, 0.30, 0.34, 0.35, 0.30])
    assert c.p_perm == pytest.approx(2 / 32)  # all five one sign: only these two of 32 flips are as extreme


def test_the_sign_flip_p_above_sixteen_pairs_is_a_seeded_monte_carlo_estimate():
    diff = np.random.default_rng(3).normal(0.3, 1.0, size=18)
    base = np.full(18, 5.0)
    c = paired_comparison(base + diff, base, resamples=20_000)
    exact = brute_force_sign_flip(base + diff - base)
    assert 0 < c.p_perm <= 1 and c.p_perm == pytest.approx(exact, abs=0.01)
    assert paired_comparison(base + diff, base, resamples=20_000) == c  # seeded
    assert paired_comparison(base + diff, base, resamples=20_000, seed=1).p_perm != c.p_perm


@pytest.mark.parametrize(("low", "high", "paper", "words", "not_words"), [
    (-5.0, 8.0, -4.3, "cannot rule out the paper's Δ", "rules out"),  # covers 0 and the paper's Δ
    (-3.0, 8.0, None, "no difference shown", "paper"),
    (-3.0, 8.0, -12.7, "no difference shown; rules out the paper's Δ", "cannot"),  # covers 0 only
    (1.0, 9.0, -4.3, "higher; rules out the paper's Δ", "cannot"),  # excludes both, on the other side
    (-9.0, -1.0, -4.3, "lower; the paper's Δ lies inside the interval", "rules out"),
    (-20.0, -15.0, -4.3, "lower, by more than the paper's Δ; rules out the paper's Δ", "cannot"),
    (-3.0, -1.0, -4.3, "lower, by less than the paper's Δ; rules out the paper's Δ", "cannot"),
    (-9.0, -1.0, None, "lower", "paper"),
])
def test_the_verdict_follows_the_interval_s_relation_to_zero_and_to_the_paper(low, high, paper, words,
                                                                             not_words):
    from depth_recipes.stats import verdict

    said = verdict(low, high, paper)
    assert words in said and not_words not in said


@given(st.floats(-30, 30), st.floats(0.01, 30), st.one_of(st.none(), st.floats(-20, 20)))
def test_the_verdict_says_rules_out_exactly_where_the_interval_excludes_the_paper_s_delta(low, width, paper):
    from depth_recipes.stats import verdict

    high = low + width
    said = verdict(low, high, paper)
    covers_zero, covers_paper = low <= 0 <= high, paper is not None and low <= paper <= high
    assert ("rules out the paper's Δ" in said) == (paper is not None and not covers_paper)
    assert ("cannot rule out the paper's Δ" in said) == (covers_zero and covers_paper)
    assert ("no difference shown" in said) == (covers_zero and not covers_paper)


# ---- the grids' tables say what their intervals say ---------------------------------------------
def summary_of(treated_change: list[float], paper: float | None) -> tuple[str, object]:
    """summarize()'s sentence for a 5-seed AbsRel comparison whose per-seed changes (in % of the
    baseline) are ``treated_change``, and the comparison's statistics."""
    from depth_recipes.ablate.tables import ablation_table, summarize

    metrics = (("abs_rel", "AbsRel", 1.0),)
    base = {s: {"abs_rel": 0.30} for s in range(5)}
    treated = {s: {"abs_rel": 0.30 * (1 + change / 100)} for s, change in enumerate(treated_change)}
    _, cells = ablation_table({"dsl": base, "meta": treated}, [("meta", "dsl")], metrics)
    return summarize("meta vs dsl", cells["meta vs dsl"], metrics, paper=paper), cells["meta vs dsl"][0]


@pytest.mark.parametrize(("changes", "paper", "says", "never"), [
    ([-9.0, 12.0, -3.0, 8.0, 2.0], -4.3, "not shown: cannot rule out the paper's Δ (-4.3 %), nor no difference",
     "rules out the"),
    ([0.5, 1.5, -0.5, 2.0, 1.0], -7.4, "no difference shown; rules out the paper's Δ (-7.4 %)", "cannot"),
    ([0.5, 1.5, -0.5, 2.0, 1.0], None, "no difference shown", "paper"),
    ([3.0, 4.0, 5.0, 3.5, 4.5], -4.3, "AbsRel is higher, and the difference survives Holm's adjustment; "
                                      "rules out the paper's Δ (-4.3 %)", "cannot"),
    ([-9.0, -11.0, -10.0, -10.5, -9.5], -12.7, "AbsRel is lower, and the difference survives Holm's adjustment, "
                                               "by less than the paper's Δ (-12.7 %); rules out", "cannot"),
    ([-3.0, -6.0, -12.0, -1.0, -8.0], -4.3, "lower", "rules out"),
    ([-3.0, -6.0, -12.0, -1.0, -8.0], -4.3, "the paper's Δ (-4.3 %) lies inside the interval", "cannot"),
])
def test_a_table_s_summary_says_what_its_interval_says_about_zero_and_the_paper(changes, paper, says, never):
    said, cell = summary_of(changes, paper)
    assert says in said and never not in said, said
    c = cell.stats
    low, high = c.change(c.ci_low), c.change(c.ci_high)
    assert ("rules out the paper's Δ" in said) == (paper is not None and not low <= paper <= high)
    assert ("lower" in said or "higher" in said) == (not low <= 0 <= high)
    assert f"80 % power at ±{c.change(c.detectable()):.1f} %" in said


def test_grid_tables_compare_with_the_paper_where_the_grid_runs_its_comparison():
    from depth_recipes.ablate import load_grid
    from depth_recipes.ablate.tables import paper_delta

    tables23 = load_grid(ROOT / "examples" / "grids" / "bench_tables23.yaml")
    hm3d, va = "synthetic/hm3d", "synthetic/va"
    assert paper_delta(tables23, "meta_init", "dsl", hm3d, va) == pytest.approx(100 * (0.163 - 0.176) / 0.176)
    assert paper_delta(tables23, "meta_init", "dsl_matched", hm3d, va) is None  # the paper has no matched DSL
    assert paper_delta(tables23, "meta_init", "dsl", hm3d, hm3d) is None  # nor an HM3D -> HM3D row
    table1 = load_grid(ROOT / "examples" / "grids" / "bench_table1.yaml")
    assert paper_delta(table1, "meta_only", "dsl", hm3d, va) == pytest.approx(100 * (0.369 - 0.456) / 0.456)
    precision = load_grid(ROOT / "examples" / "grids" / "precision_pilot.yaml")
    assert all(paper_delta(precision, t, b, hm3d, va) is None for t, b in precision.comparisons)  # bf16 vs fp32


def test_the_archived_tables_state_the_verdict_of_their_intervals():
    # docs/grids/bench_tables23/tables.md, regenerated from its results.csv, says for each zero-shot
    # +Meta vs DSL what its paired-t interval says about 0 and the paper's Δ.
    from depth_recipes.ablate.forest import PAPER_ABS_REL, paper_change, read_results, scores

    grid = ROOT / "docs" / "grids" / "bench_tables23"
    text, rows = (grid / "tables.md").read_text(), read_results(grid)
    for test in ("va", "nyu", "replica"):
        key = ("synthetic/hm3d", f"synthetic/{test}")
        a, b = (scores(rows, m, encoder="resnet18", train=key[0], test=key[1]) for m in ("meta_init", "dsl"))
        c = paired_comparison(a, b, metric="abs_rel")
        paper = paper_change(*PAPER_ABS_REL["tables23"][key])
        section = text.split(f"### synthetic/hm3d → synthetic/{test} ")[1].split("###")[0]
        [line] = [s for s in section.splitlines() if s.startswith("* resnet18 +Meta (Algorithm 1) vs DSL:")]
        assert f"over {c.n} paired seeds" in line
        assert c.verdict(paper).split(" (")[0].split(";")[0].split(",")[0] in line
        assert ("rules out the paper's Δ" in line) == ("rules out" in c.verdict(paper).replace("cannot rule out", ""))
