"""The Layout section of docs/architecture.md lists every module of the tree, one line each, and
nothing else; the scripts outside the packages sit where their kind says; no module of the
packages holds more than one screenful of jobs (``MAX_LINES``)."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("imitate_data", "agents", "tests", "benchmarks", "reproduce", "scripts")
ARCHITECTURE = ROOT / "docs" / "architecture.md"
PACKAGES = ("imitate_data", "agents")
MAX_LINES = 400  # past this a module has grown a second job: split it by job


def listed() -> set[str]:
    """The paths the Layout section's tree names (indentation: four spaces a folder level)."""
    text = ARCHITECTURE.read_text()
    section = text[text.index("## Layout"):].split("\n## ")[0]
    paths, stack = set(), []
    for line in section.splitlines():
        if not line.startswith("    ") or not line.strip():
            continue
        depth = (len(line) - len(line.lstrip(" "))) // 4 - 1
        name = line.split()[0]
        del stack[depth:]
        if name.endswith("/"):
            stack.append(name)
        paths.add("".join(stack if name.endswith("/") else stack + [name]))
    return paths


def test_the_layout_lists_every_module_and_only_modules_that_exist():
    names = listed()
    modules = {p.relative_to(ROOT).as_posix() for folder in FOLDERS for p in (ROOT / folder).rglob("*.py")}
    assert sorted(modules - names) == [], "modules missing from the Layout of docs/architecture.md"
    assert sorted(p for p in names if not (ROOT / p).exists()) == [], "the Layout names what does not exist"


def test_benchmarks_are_speed_benchmarks_and_no_script_reaches_into_tests():
    """benchmarks/ holds the bench_*.py speed benchmarks only; no script outside the packages puts
    tests/ on sys.path (what they share with the tests is imitate_data.testing)."""
    assert sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("bench_")) == []
    scripts = [p for folder in ("benchmarks", "reproduce", "scripts") for p in (ROOT / folder).rglob("*.py")]
    assert scripts and [p.relative_to(ROOT).as_posix() for p in scripts if "sys.path" in p.read_text()] == []


def test_no_module_of_the_packages_is_over_400_lines():
    long = {p.relative_to(ROOT).as_posix(): n for package in PACKAGES for p in (ROOT / package).rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}
