"""The VLM-stage speed benchmark (scripts/bench_vlm_speed.py): its chain analysis, its verdict on
fixed numbers, and one short run against the fake server in its own process (the queries it
sends and a verdict that agrees with the times it printed; how fast is the benchmark's own
verdict, `make bench-vlm`, not a test on a shared machine)."""

import importlib.util
import re
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_vlm_speed.py"
spec = importlib.util.spec_from_file_location("bench_vlm_speed", SCRIPT)
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def q(name, kind, *after):
    return {"name": name, "kind": kind, "after": list(after)}


def test_longest_chain_follows_what_each_query_waited_for():
    queries = [
        q("bin-0", "bin"),
        q("bin-1", "bin"),
        q("cross-bin", "cross_bin", "bin-0", "bin-1"),
        q("s-a", "verify_same", "bin-0"),
        q("d-a", "verify_different", "s-a"),
        q("s-b", "verify_same", "cross-bin"),
        q("d-b", "verify_different", "s-b"),
        q("s-c", "verify_same", "bin-1"),
    ]
    assert bench.longest_chain(queries) == ["bin", "cross_bin", "verify_same", "verify_different"]
    assert bench.longest_chain(queries[:1] + queries[3:5]) == ["bin", "verify_same", "verify_different"]
    assert bench.longest_chain(queries[:2]) == ["bin"]
    assert bench.longest_chain([]) == []


def test_verdict_is_the_four_latencies_plus_rendering_bound():
    bound, passed, text = bench.verdict(4.5, 1.0, 0.7)
    assert bound == pytest.approx(4.7) and passed and text == "PASS by 0.200 s"
    assert bench.verdict(5.0, 1.0, 0.7)[1:] == (False, "FAIL by 0.300 s")
    assert bench.verdict(4.7, 1.0, 0.7)[1:] == (True, "PASS by 0.000 s")  # on the bound passes
    assert bench.verdict(0.85, 0.2, 0.0)[1:] == (False, "FAIL by 0.050 s")  # 4 L alone: 0.8 s


def test_short_run_prints_every_kind_and_the_verdict_of_its_numbers(capsys):
    rc = bench.main(["--nodes", "8", "--frames", "4", "--latency", "0.2"])
    out = capsys.readouterr().out
    assert "2 x 8 nodes, L = 0.20 s per request" in out
    # The seeded scene and the scripted server fix the queries: 5 bins, then the cross-bin pass,
    # 9 candidates each asked both questions.
    for kind, n in (("bins", 5), ("cross_bin", 1), ("verify_same", 9), ("verify_different", 9)):
        assert re.search(rf"^  {kind} +{n} queries  0 failed  first sent ", out, re.M), kind
    assert (
        "requests 24 (0 retried); longest chain of dependent requests: 4 (bin -> cross_bin -> verify_same -> "
        "verify_different)" in out
    )
    render = float(re.search(r"^rendering ([\d.]+) s", out, re.M).group(1))
    total, bound, outcome, margin = re.search(
        r"^total ([\d.]+) s; bound 4 L \+ rendering = ([\d.]+) s: (PASS|FAIL) by ([\d.]+) s$", out, re.M
    ).groups()
    total, bound, margin = float(total), float(bound), float(margin)
    assert bound == pytest.approx(0.8 + render, abs=0.006)  # rendering is printed to 10 ms
    assert margin == pytest.approx(abs(bound - total), abs=0.0016)  # three printed roundings
    if abs(bound - total) > 0.001:  # (closer, the rounding of the printed times decides)
        assert outcome == ("PASS" if total < bound else "FAIL")
    assert rc == (0 if outcome == "PASS" else 1)
