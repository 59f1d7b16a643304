"""The README's suite times are the committed durations JSON's (no suite time typed by hand)."""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_quotes_the_committed_test_durations():
    durations = json.loads((ROOT / "benchmarks" / "test_durations.json").read_text())
    readme = (ROOT / "README.md").read_text()
    fast, full = durations["fast"], durations["full"]
    assert f"the fast one {fast['tests']} tests in {fast['total_seconds']:.0f} s" in readme
    assert f"the full suite {full['tests']} tests in {full['total_seconds']:.0f} s" in readme
    assert f"fresh clone takes {full['total_seconds']:.0f} s" in readme
