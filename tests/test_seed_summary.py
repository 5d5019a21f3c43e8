"""Summaries over pretraining seeds: the paired t-interval and the tables built from seed rows."""

import numpy as np
import pytest
from scipy import stats

from fgcltp_jax.eval import Table
from fgcltp_jax.eval.seed_summary import paired_interval, seed_tables, split_row


def test_paired_interval_equals_scipys_paired_t_test():
    r = np.random.default_rng(0)
    a, b = r.normal(0.80, 0.01, size=5), r.normal(0.79, 0.01, size=5)
    mean, low, high = paired_interval(a - b)
    reference = stats.ttest_rel(a, b).confidence_interval(0.95)
    np.testing.assert_allclose([mean, low, high], [np.mean(a - b), reference.low, reference.high], rtol=1e-12)
    # the same by hand: mean +- t(0.975, 4) sd / sqrt(5)
    half = 2.7764451051977987 * np.std(a - b, ddof=1) / np.sqrt(5)
    np.testing.assert_allclose([low, high], [mean - half, mean + half], rtol=1e-9)
    assert np.isnan(paired_interval([0.1])[1])
    with pytest.raises(ValueError, match="non-finite"):
        paired_interval([0.1, float("nan")])
    with pytest.raises(ValueError, match="non-empty"):
        paired_interval([])


def test_seed_tables_pair_by_seed_and_mark_only_intervals_apart_from_zero():
    assert split_row("fgcltp s3") == ("fgcltp", 3) and split_row("fgcltp +disp s12") == ("fgcltp +disp", 12)
    assert split_row("fgcltp") is None and split_row("majority class") is None
    rows = []
    for seed in range(4):
        rows.append((f"fgcltp s{seed}", 0.80 + 0.01 * seed, 0.5))
        rows.append((f"cltp s{seed}", 0.80 + 0.01 * seed + 0.05, 0.5 + 0.02 * (-1) ** seed))  # +0.05 exactly; a noisy zero
    rows.append(("cltp s9", 0.1, 0.1))  # a seed fgcltp lacks: in cltp's spread, not in the pairs
    tables, numbers = seed_tables(Table("fig5", "Probes", ("method", "depth", "area"), tuple(rows)), "fgcltp")
    spread, diff = tables
    assert spread.stem == "fig5_seeds" and diff.stem == "fig5_vs_fgcltp"
    assert spread.rows[0][:2] == ("fgcltp", 4) and spread.rows[0][2].startswith("0.815 ± 0.013")
    (cltp,) = diff.rows
    assert cltp[:2] == ("cltp", 4)
    depth, area = numbers["difference"]["cltp"]
    assert depth["pairs"] == 4 and depth["mean"] == pytest.approx(0.05) and depth["apart"] and cltp[2].endswith("*")
    assert area["mean"] == pytest.approx(0.0) and not area["apart"] and not cltp[3].endswith("*")
    assert numbers["seeds"]["cltp"] == [0, 1, 2, 3, 9]
    # one seed a variant: no summary; a table of other rows: none either
    assert seed_tables(Table("t", "T", ("method", "x"), (("fgcltp s0", 1.0), ("cltp s0", 2.0))), "fgcltp") == ([], {})
    assert seed_tables(Table("t", "T", ("method", "x"), (("fgcltp", 1.0),)), "fgcltp") == ([], {})
    # several rows a seed (Table III's domains): not a table of one figure a seed
    assert seed_tables(Table("t", "T", ("method", "domain", "x"), tuple((f"fgcltp s{s}", d, 1.0) for s in (0, 1) for d in "ab")), "fgcltp") == ([], {})
