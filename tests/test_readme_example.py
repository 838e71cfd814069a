"""The own-system examples run as written: the README's one-input example and the library guide's two-input one."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guide.md"


def run_section(tmp_path, heading: str, page: Path = README) -> str:
    """Runs the first Python block after `page`'s `heading` line as a script; returns its stdout."""
    section = page.read_text().split(heading + "\n", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    script = tmp_path / "example.py"
    script.write_text(code)
    result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "final x" in result.stdout
    return result.stdout


def test_readme_own_system_example_runs(tmp_path):
    run_section(tmp_path, "## Your own system")
    assert (tmp_path / "estimator.onnx").exists()


def test_guide_two_input_example_runs(tmp_path):
    stdout = run_section(tmp_path, "## Your own system with two inputs", GUIDE)
    interventions = int(re.search(r"(\d+) interventions", stdout).group(1))
    assert interventions > 0  # the circle would leave the square unfiltered
    assert (tmp_path / "unicycle_estimator.onnx").exists()
