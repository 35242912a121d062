"""The README's Layout section lists every module of the tree, one line each, and nothing else."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("imitate_data", "agents", "tests", "benchmarks")


def listed() -> set[str]:
    """The paths the Layout section's tree names (indentation: four spaces a folder level)."""
    text = (ROOT / "README.md").read_text()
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
    assert sorted(modules - names) == [], "modules missing from the README's Layout"
    assert sorted(p for p in names if not (ROOT / p).exists()) == [], "the Layout names what does not exist"
