"""benchmarks/paper.py, the paper's evaluation in one command (issue 32): its --quick run end to end
on a small built-in, in a subprocess (a benchmark script, compiled with the faster legacy emitters:
its numbers are not checked, only that every figure and a verdict reach the report)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

from conftest import REPO, fast_compile_env

VERDICTS = ("holds", "does not hold", "not resolved by the reference")


def test_paper_quick_writes_every_figure_and_verdicts(tmp_path):
    out = tmp_path / "report"
    env = fast_compile_env(JAX_PLATFORMS="cpu", JAXMCV_BENCH_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "paper.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "wrote benchmarks/RESULTS.md" not in r.stdout   # --quick writes no section
    report = (out / "report.md").read_text()
    for heading in ("### Table 1", "### Figs. 1, 6, 7", "### Fig. 8", "### Fig. 10", "### Fig. 11", "### Fig. 12",
                    "### The paper's statements at a glance"):
        assert heading in report, heading
    assert re.search(r"\| \*\*(" + "|".join(VERDICTS) + r")\*\*", report)
    verdicts = json.loads((out / "verdicts.json").read_text())
    assert {v["figure"] for v in verdicts} >= {"Figs. 1, 6, 7", "Fig. 8", "Fig. 10", "Fig. 12"}
    assert all(v["verdict"] in VERDICTS for v in verdicts)
    viewers = list(out.glob("*/index.html"))
    assert len(viewers) == 1 and (viewers[0].parent / "convergence.png").is_file()
    assert viewers[0].parent.name in (out / "index.html").read_text()
