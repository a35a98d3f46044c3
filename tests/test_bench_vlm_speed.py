"""The VLM-stage speed benchmark (scripts/bench_vlm_speed.py): its chain analysis and one short
run against the fake server in its own process (what it prints, not how fast: the speed bound
itself is the benchmark's verdict, `make bench-vlm`)."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_vlm_speed.py"
spec = importlib.util.spec_from_file_location("bench_vlm_speed", SCRIPT)
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def q(name, kind, *after):
    return {"name": name, "kind": kind, "after": list(after)}


def test_longest_chain_follows_what_each_query_waited_for():
    queries = [q("bin-0", "bin"), q("bin-1", "bin"), q("cross-bin", "cross_bin", "bin-0", "bin-1"),
               q("s-a", "verify_same", "bin-0"), q("d-a", "verify_different", "s-a"),
               q("s-b", "verify_same", "cross-bin"), q("d-b", "verify_different", "s-b"),
               q("s-c", "verify_same", "bin-1")]
    assert bench.longest_chain(queries) == ["bin", "cross_bin", "verify_same", "verify_different"]
    assert bench.longest_chain(queries[:1] + queries[3:5]) == ["bin", "verify_same", "verify_different"]
    assert bench.longest_chain(queries[:2]) == ["bin"]
    assert bench.longest_chain([]) == []


def test_short_run_prints_every_kind_and_the_verdict(capsys):
    rc = bench.main(["--nodes", "8", "--frames", "4", "--latency", "0.2"])
    out = capsys.readouterr().out
    assert "2 x 8 nodes, L = 0.20 s per request" in out
    for kind in ("bins", "cross_bin", "verify_same", "verify_different"):
        assert f"  {kind} " in out
    assert "longest chain of dependent requests: 4 (bin -> cross_bin -> verify_same -> verify_different)" in out
    verdict = next(line for line in out.splitlines() if line.startswith("total "))
    assert ("PASS by" in verdict) == (rc == 0) and ("FAIL by" in verdict) == (rc == 1)
    assert "0 failed" in out and "failed  " not in out.replace("0 failed  ", "")
