"""The ablation benchmark's rows and table (the benchmark itself is `make bench-vlm`)."""

import argparse
import json

import pytest

from prose.config import ConfigError, MatcherConfig
from prose.eval.bench_correspondence import ROWS, row_config, run_bench, table
from prose.eval.metrics import correspondence_counts


def test_rows_switch_one_component_each():
    base = MatcherConfig(bins=4)
    full = row_config(base, ROWS["full method"])
    assert full.backend == "simulated" and full.bins == 4 and full.verify == "both" and full.use_bins and full.cross_bin
    assert row_config(base, ROWS["without bins"]).use_bins is False
    assert row_config(base, ROWS["without verification"]).verify == "none"
    assert row_config(base, ROWS["without cross-bin pass"]).cross_bin is False
    with pytest.raises(ConfigError, match="verify"):
        row_config(base, {"verify": "twice"})


def test_table_averages_over_pairs():
    truth = {(0, 0), (1, 1)}

    def row(pairs, registered):
        m = correspondence_counts(pairs, truth).to_json()
        return {"correspondence": m, "registered": registered, "candidates": m, "queries": 3}

    results = [{"rows": {"full method": row([(0, 0)], True)}}, {"rows": {"full method": row([(0, 1)], False)}}]
    text = table(results, ["full method"])
    # NP (1 + 0) / 2, NR (0.5 + 0) / 2, F1 (2/3 + 0) / 2, CR 1/2, RR 1/2
    assert "| full method | 50.0 | 25.0 | 33.3 | 50.0 | 50 % | 50.0 | 3.0 |" in text


def test_unknown_rows_are_refused_before_any_pair(tmp_path):
    args = argparse.Namespace(
        synth_options=None,
        rows="full method,no such row",
        out=str(tmp_path),
        pairs=1,
        seed=0,
        config=None,
        preset=None,
        keep=False,
    )
    with pytest.raises(ConfigError, match="no such row"):
        run_bench(args)


def test_one_pair_end_to_end(tmp_path, capsys):
    args = argparse.Namespace(
        synth_options=None,
        rows="full method,without verification",
        out=str(tmp_path),
        pairs=1,
        seed=1000,
        config=None,
        preset="provided-masks",
        keep=False,
    )
    assert run_bench(args) == 0
    doc = json.loads((tmp_path / "bench-correspondence.json").read_text())
    (pair,) = doc["pairs"]
    full, raw = pair["rows"]["full method"], pair["rows"]["without verification"]
    assert full["correspondence"]["n_gt"] == len(pair["truth"]) > 0
    assert full["correspondence"]["n_predicted"] <= raw["correspondence"]["n_predicted"]  # verification only removes
    assert full["n_rounds"] == 4 and raw["n_rounds"] == 2
    out = capsys.readouterr().out
    c = full["correspondence"]
    assert (
        f"pair 1000: nodes {pair['nodes']}, {c['n_gt']} GT pairs; full method: {c['n_correct']}/{c['n_predicted']} "
        "correct" in out
    )
    assert "| without verification |" in doc["table"] and not list(tmp_path.glob("pair-*"))
