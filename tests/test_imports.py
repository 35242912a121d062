"""The import graph of both packages, read from the source with ``ast`` (every import statement
at any depth: inside functions and ``if TYPE_CHECKING:`` too, since each is a dependency): no
circles, ``imitate_data`` never imports ``agents``, and ``agents`` reads ``imitate_data`` through
its face (the dataset API, ``imitate_data.__all__``) and, by name, the few helpers it shares with the
zoo's trainer (``SHARED_WITH_AGENTS``)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("imitate_data", "agents")
# The modules of imitate_data besides its face that agents may import from, and the names it may
# take from each: what the learners share with the zoo's trainer, not part of the dataset API.
SHARED_WITH_AGENTS = {
    "imitate_data.nn": {"FP32Linear", "LOG_STD_MAX", "LOG_STD_MIN", "TwinQ", "gaussian_log_density", "orthogonal_init",
                        "tanh_log_det"},
    "imitate_data.collect": {"Rollouts", "roll_out"},
    "imitate_data.files": {"TensorFileError", "atomic_file", "atomic_torch_save", "atomic_write_text",
                           "available_memory", "check_folder", "file_lock", "format_bytes", "load_tensors",
                           "machine_cores"},
    "imitate_data.progress": {"progress_bar"},
    "imitate_data.cli": {"parse_arguments"},
}


def modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the packages (a package is its ``__init__``)."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> list[tuple[str, list[str]]]:
    """(module imported, names taken from it) for each import of ``name`` that names one of ``known``:
    ``from a import b`` counts as importing ``a.b`` where that is a module, else ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = alias.name
                while target and target not in known:  # import a.b.c names the deepest module it reaches
                    target = target.rpartition(".")[0]
                if target:
                    out.append((target, []))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                if f"{base}.{alias.name}" in known:
                    out.append((f"{base}.{alias.name}", []))
                elif base in known:
                    out.append((base, [alias.name]))
    return out


def graph() -> dict[str, dict[str, list[str]]]:
    """module -> {imported module: names taken from it}."""
    known = modules()
    edges: dict[str, dict[str, list[str]]] = {}
    for name, path in known.items():
        edges[name] = {}
        for target, names in imports(name, path, known):
            if target != name:
                edges[name].setdefault(target, []).extend(names)
    return edges


def cycle(edges: dict[str, dict[str, list[str]]]) -> list[str] | None:
    """One circle of the graph (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in edges.get(node, {}):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def public_names() -> set[str]:
    tree = ast.parse((ROOT / "imitate_data" / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    raise AssertionError("imitate_data/__init__.py defines no __all__")


def test_the_import_graph_has_no_circles():
    assert cycle(graph()) is None, f"import circle: {' -> '.join(cycle(graph()))}"


def test_imitate_data_never_imports_agents():
    wrong = {name: sorted(t for t in targets if t.split(".")[0] == "agents")
             for name, targets in graph().items() if name.split(".")[0] == "imitate_data"}
    assert {name: t for name, t in wrong.items() if t} == {}


def test_agents_reads_imitate_data_through_its_public_names_and_the_shared_helpers():
    allowed = {"imitate_data": public_names(), **SHARED_WITH_AGENTS}
    wrong = []
    for name, targets in graph().items():
        if name.split(".")[0] != "agents":
            continue
        for target, names in targets.items():
            if target.split(".")[0] != "imitate_data":
                continue
            if target not in allowed or not names:  # a whole module imported: not a name by name
                wrong.append(f"{name} imports {target}")
            else:
                wrong += [f"{name} imports {target}.{n}, not allowed" for n in names if n not in allowed[target]]
    assert wrong == []


def test_the_face_is_the_dataset_api():
    """The helpers shared with agents are not re-exported through the face."""
    shared = set().union(*SHARED_WITH_AGENTS.values())
    assert sorted(public_names() & shared) == []


ANALYSES = ("reproduce", "benchmarks", "scripts")  # the scripts outside the packages that read runs and results
RAY_DRIVER = "agents.campaign.sweep"
# The modules that write the campaign's reports: they read results and the protocol's rules, never a run's driver.
REPORTS = ("agents.campaign.protocol", "agents.campaign.cells", "agents.campaign.render", "agents.campaign.results",
           "agents.campaign.runs")


def script_imports() -> dict[str, list[tuple[str, list[str]]]]:
    """Script path -> its imports of the packages' modules, for every script of ``ANALYSES``."""
    known = modules()
    return {path.relative_to(ROOT).as_posix(): imports(path.stem, path, known)
            for folder in ANALYSES for path in sorted((ROOT / folder).rglob("*.py"))}


def algorithm_modules() -> set[str]:
    """The modules ``agents.registry`` takes the algorithms of ``ALGORITHMS`` from."""
    return {target for target in graph()["agents.registry"] if target != "agents.algorithm"}


def test_analyses_and_reports_never_import_the_ray_driver():
    """Analyses (reproduce/, benchmarks/, scripts/) restore runs through ``agents.campaign.runs``
    and reports read results; only ``imitate-sweep`` (``agents.campaign.cli``) and benchmarks/bench_sweep.py,
    which times the driver, import the Ray driver."""
    wrong = [f"{script} imports {RAY_DRIVER}" for script, found in script_imports().items()
             if script != "benchmarks/bench_sweep.py" and any(target == RAY_DRIVER for target, _ in found)]
    wrong += [f"{name} imports {RAY_DRIVER}" for name in REPORTS if RAY_DRIVER in graph()[name]]
    assert wrong == []


def test_no_module_reads_another_algorithms_internals():
    """The rule: an algorithm module (one ``agents.registry`` takes an algorithm from) is read only
    through the registry, by name. So the registry is the one module of the packages, and the
    analyses, that imports an algorithm module (tests aside: they test each one's internals), no
    algorithm module imports another (what two share lives in a module of its own: ``dual_v``,
    ``td3bc``, ``discriminator``), and the settings rule of ``recoil``
    (``agents.campaign.recoil_settings``), which the reports read, imports no algorithm at all."""
    algorithms = algorithm_modules()
    assert {"agents.recoil", "agents.recoil_eq15", "agents.ivlearn", "agents.smodice"} <= algorithms
    edges = graph()
    wrong = [f"{name} imports {target}" for name, targets in edges.items() if name != "agents.registry"
             for target in targets if target in algorithms]
    wrong += [f"{script} imports {target}" for script, found in script_imports().items()
              for target, _ in found if target in algorithms]
    assert wrong == []
    assert not {t for t in edges["agents.campaign.recoil_settings"] if t.split(".")[0] == "agents"}


def test_the_graph_sees_what_it_checks():
    """The reader itself: it finds the packages' modules and edges it must (a reader that saw
    nothing would pass the tests above)."""
    edges = graph()
    assert "imitate_data.sources.zoo" in edges and "agents.loop" in edges
    assert "imitate_data.storage" in edges["imitate_data.compose"]
    assert edges["agents.loop"]["imitate_data"]  # names taken from the face
    assert cycle({"a": {"b": []}, "b": {"c": []}, "c": {"a": []}}) == ["a", "b", "c", "a"]
