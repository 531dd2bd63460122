import ast

from conftest import ROOT

# A module may import only from its own rank or a lower one: matching <- landmarks <- service's parts <- the CLI.
RANKS = {"matching": 0, "landmarks": 1, "service.config": 1.5, "service.transport": 2, "service.datasets": 2, "service.server": 3, "service.view": 3,
         "service.offline": 3.5,
         "service.bench": 4, "service.evaluation": 5, "service": 6}


def _rank(dotted: str) -> tuple[str, int]:
    for prefix in sorted(RANKS, key=len, reverse=True):
        if dotted == prefix or dotted.startswith(prefix + "."):
            return prefix, RANKS[prefix]
    raise AssertionError(f"{dotted}: not in a known folder")


def _imports(path, module: str):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:  # relative: resolved against the module's package
            yield ".".join(module.split(".")[:-node.level] + ([node.module] if node.module else []))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fieldloc."):
            yield node.module.removeprefix("fieldloc.")
        elif isinstance(node, ast.Import):
            yield from (a.name.removeprefix("fieldloc.") for a in node.names if a.name.startswith("fieldloc."))


def test_imports_run_one_way():
    wrong = []
    for path in sorted(p for folder in ("matching", "landmarks", "service") for p in (ROOT / folder).rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        own, rank = _rank(module)
        for target in _imports(path, module):
            if target == "configs":
                continue
            other, other_rank = _rank(target)
            if other_rank > rank or (other_rank == rank and other != own):
                wrong.append(f"{module} imports {target}")
    assert not wrong, wrong


def test_service_parts_are_folders_and_only_its_config_and_the_demo_sit_at_the_top():
    top = sorted(p.name for p in (ROOT / "service").glob("*.py"))
    assert top == ["__init__.py", "config.py", "demo.py"]
    for part in ("cli", "transport", "server", "datasets", "view", "offline", "bench", "evaluation"):
        assert (ROOT / "service" / part / "__init__.py").is_file()


def _sources():
    return sorted(p for folder in ("matching", "landmarks", "service") for p in (ROOT / folder).rglob("*.py"))


def test_files_and_functions_stay_small():
    """A source file is at most 400 lines and a function at most 60, so each change lands in one small place."""
    long_files = [f"{p.relative_to(ROOT)}: {n}" for p in _sources() if (n := len(p.read_text().splitlines())) > 400]
    long_functions = [f"{p.relative_to(ROOT)}:{f.lineno} {f.name}: {f.end_lineno - f.lineno + 1}"
                      for p in _sources() for f in ast.walk(ast.parse(p.read_text()))
                      if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) and f.end_lineno - f.lineno >= 60]
    assert not long_files and not long_functions, long_files + long_functions


def test_the_server_is_a_composition_of_small_parts():
    assert len((ROOT / "service" / "server" / "server.py").read_text().splitlines()) < 200
