"""The user documentation: generated blocks equal what their artefacts give, the README stays a
landing page, its commands run, no page carries history, and every relative link resolves."""

import contextlib
import importlib.util
import io
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
NEW_PAGES = ["getting_started", "guide", "cli", "cluster", "scalar", "cbf_comparison", "guarantee", "glossary"]


def _load_generator():
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


generate = _load_generator()


@pytest.fixture(scope="module")
def rendered():
    """Every block on a page, rendered once from the committed artefacts."""
    names = {name for page in generate.pages() for name in generate.blocks_in(page.read_text())}
    return {name: generate.render(name) for name in names}


def guardian(argv: list[str]) -> int:
    """Runs `guardian ARGV` in this process; returns its exit status."""
    from guardian import cli
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            return cli.main(argv)
        except SystemExit as exit_:
            return 0 if exit_.code is None else exit_.code


def test_generated_blocks_equal_their_artefacts(rendered):
    assert generate.drift(rendered) == [], "run python docs/generate.py"


def test_every_block_is_on_a_page_and_the_required_ones_exist(rendered):
    assert set(rendered) == set(generate.BLOCKS)
    assert "results" in generate.blocks_in(README.read_text())
    assert "cli" in generate.blocks_in((ROOT / "docs" / "cli.md").read_text())
    assert "latency" in rendered


def test_a_changed_number_in_an_artefact_is_drift(tmp_path, rendered):
    docs = tmp_path / "docs"
    for path in generate.BLOCKS["results"].artefacts:
        (docs / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / "docs" / path, docs / path)
    artefact = docs / "runs" / "scalar_eps0.1.json"
    data = json.loads(artefact.read_text())
    data["filters"]["none"]["violations"] += 1
    artefact.write_text(json.dumps(data))
    changed = generate.render("results", docs)
    assert changed != generate.blocks_in(README.read_text())["results"]
    assert f"no filter {data['filters']['none']['violations']} /" in changed
    stale = generate.drift({**rendered, "results": changed})
    assert stale == ["README.md: results"]


def test_the_check_exits_1_on_drift_and_0_without(tmp_path, capsys):
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs, ignore=shutil.ignore_patterns("*.md", "*.png", "*.py"))
    assert generate.main(["--check", "--docs", str(docs)]) == 0
    bench = json.loads((docs / "bench.json").read_text())
    bench["latency"]["scalar"]["exact"]["step"]["median_ms"] *= 2
    (docs / "bench.json").write_text(json.dumps(bench))
    assert generate.main(["--check", "--docs", str(docs)]) == 1
    assert "docs/guide.md: latency" in capsys.readouterr().out


def test_the_artefacts_record_the_command_the_generator_names():
    for path, command in generate.ARTEFACTS.items():
        file = ROOT / "docs" / path
        if file.exists() and path.startswith("runs/scalar"):
            assert json.loads(file.read_text())["command"] == command


def test_readme_is_a_landing_page():
    text = README.read_text()
    assert len(text) <= 12_000, f"README.md has {len(text)} characters"
    for needle in ("guardian models", "guardian run --help", "guardian certify", "guardian.gym",
                   "python -m pip install -e '.[dev]'", "python -m pytest -q", "docs/glossary.md"):
        assert needle in text, needle


def readme_commands() -> list[str]:
    """Returns every shell command of the README's bash blocks (continuations joined, comments dropped)."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens:
                commands.append(tokens)
    return commands


CHEAP = {("guardian", "--help"), ("guardian", "run", "--help"), ("guardian", "config", "show", "scalar")}


def help_form(tokens: list[str]) -> list[str]:
    """Returns the command reduced to its subcommand's --help (`guardian run taxinet ... --help`)."""
    if tokens[0] == "guardian":
        keep = 3 if tokens[1] in ("run", "audit", "sweep") and len(tokens) > 2 and not tokens[2].startswith("-") else 2
        return tokens[:keep] + ["--help"]
    if tokens[:3] == ["python", "-m", "pip"]:
        return tokens[:4] + ["--help"]
    if tokens[:3] == ["python", "-m", "pytest"]:
        return tokens[:3] + ["--version"]
    raise AssertionError(f"README command of no known kind: {' '.join(tokens)}")


def test_every_readme_command_runs_or_its_help_does():
    commands = readme_commands()
    assert any(c[:2] == ["guardian", "run"] for c in commands)
    for tokens in commands:
        argv = tokens if tuple(tokens) in CHEAP else help_form(tokens)
        if argv[0] == "guardian":
            assert guardian(argv[1:]) == 0, " ".join(argv)
        else:
            result = subprocess.run([sys.executable, *argv[1:]], capture_output=True, text=True, timeout=120)
            assert result.returncode == 0, (" ".join(argv), result.stderr[-500:])


def test_the_guardian_command_is_installed():
    assert subprocess.run([shutil.which("guardian") or "guardian", "--help"], capture_output=True,
                          timeout=120).returncode == 0


HISTORY = re.compile(r"session|issue [0-9]|/tmp/", re.I)
ALLOWED = re.compile(r"pytest session|onnxruntime|InferenceSession", re.I)


@pytest.mark.parametrize("page", ["README.md"] + [f"docs/{name}.md" for name in NEW_PAGES])
def test_no_history(page):
    lines = [(i, line) for i, line in enumerate((ROOT / page).read_text().splitlines(), 1)
             if HISTORY.search(line) and not ALLOWED.search(line)]
    assert lines == [], f"{page}: history: {lines}"


def test_every_relative_link_points_to_a_file():
    broken = []
    for page in generate.pages():
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = target.split("#", 1)[0]
            if not (page.parent / path).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert broken == []


def test_the_landmark_line_comes_from_its_artefact_once_there_is_one(tmp_path):
    docs = tmp_path / "docs"
    for path in generate.BLOCKS["results"].artefacts:
        (docs / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / "docs" / path, docs / path)
    assert "not committed yet" in generate.render("results", docs)
    panel = {"trajectories": 20, "trajectories_starting_outside_omega_star": 0, "step_time_ms": 0.42}
    panels = {f"{layout}/{name}": {**panel, "trajectories_leaving_square": 0 if name == "guardian" else 20}
              for layout in ("square", "triangle") for name in ("hj", "guardian")}
    (docs / generate.LANDMARKS).write_text(json.dumps({"panels": panels}))
    line = next(row for row in generate.render("results", docs).splitlines() if "Landmark" in row)
    assert "GUARDIAN 0 of 20 (square), 0 of 20 (triangle); standard HJ 20 of 20, 20 of 20" in line
    assert "runs/landmarks.json" in line
