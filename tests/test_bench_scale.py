"""``prose bench-scale``: the per-stage peak memory sampler and the tables."""

import time

import numpy as np

from prose.eval.bench_scale import format_size, format_summary, peak_rss


def test_peak_rss_sees_a_temporary_allocation_inside_the_block():
    with peak_rss(before := {}):
        pass
    with peak_rss(during := {}):
        block = np.ones(200 * 2**20 // 8)  # 200 MB, touched
        time.sleep(0.2)  # held for 20 sampling periods (the sampler needs a turn on a loaded machine)
        del block
    assert during["peak_mb"] - before["peak_mb"] > 150


def test_tables_report_stages_and_cost_per_frame():
    run = {
        "stages": [{"stage": "geometry (reference)", "wall_s": 1.5, "cpu_s": 1.25, "peak_rss_mb": 800.0}],
        "wall_s": 3.0,
        "cpu_s": 2.0,
        "peak_rss_mb": 900.0,
        "valid": True,
    }
    assert "| geometry (reference) | 1.50 | 1.25 | 800 |" in format_size(30, run)
    summary = format_summary({30: run, 100: {**run, "cpu_s": 8.0, "peak_rss_mb": 1000.0}})
    assert summary[-2] == "| 30 | 3.0 | 2.0 | 900 | 33 | 15.0 | True |"
    assert summary[-1] == "| 100 | 3.0 | 8.0 | 1000 | 40 | 5.0 | True |"
