"""The package's import layering, read from its own AST: a house whose arrows all point one way.

Every ``import`` counts, at module level, inside functions and under ``TYPE_CHECKING`` alike: a
cycle hidden in function scope is still a cycle for the reader. Packages may import only the
floors below them (:data:`ALLOWED`); the deprecated shims kept for one release are the only
exceptions, listed in :data:`SHIMS`.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_coda"

# what each sub-package (or top-level module) may import, besides itself; "train" is the top floor
ALLOWED = {
    "utils": set(),
    "checkpoint": set(),
    "data": {"utils", "checkpoint"},
    "cli": {"data", "utils"},
    "envs": {"data", "utils"},
    "modules": {"data", "utils"},
    "objectives": {"data", "modules", "utils"},
    "diffusion": {"data", "utils", "checkpoint"},
    "replay": {"data", "diffusion", "utils", "checkpoint"},
    "collectors": {"data", "diffusion", "replay", "utils", "checkpoint"},
    "realism": {"data", "diffusion", "utils"},
    "train": {"data", "diffusion", "replay", "collectors", "envs", "modules", "objectives", "realism", "utils",
              "checkpoint", "cli"},
    "<root>": {"data", "diffusion", "replay", "collectors", "envs", "modules", "objectives", "realism", "utils",
               "checkpoint"},
}
# deprecated re-exports of moved code (one release): (importing module, imported module)
SHIMS = {
    ("torchrl_coda.data.collect", "torchrl_coda.train.collect"),
    ("torchrl_coda.data.behaviour", "torchrl_coda.train.behaviour"),
    ("torchrl_coda.data", "torchrl_coda.envs.polynomial"),  # make_polynomial_dataset, lazily
}


def module_files() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """``module -> package modules it imports`` (every import statement anywhere in the file)."""
    files = module_files()
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                candidates = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                candidates = [mod] + [f"{mod}.{a.name}" for a in node.names]
            else:
                continue
            targets |= {c for c in candidates if c in files and c != name}
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def floor(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def test_the_graph_sees_function_local_and_type_checking_imports(tmp_path):
    graph = import_graph()
    # function-local: make_polynomial_dataset is re-exported lazily inside data/__init__'s __getattr__
    assert "torchrl_coda.envs.polynomial" in graph["torchrl_coda.data"]
    # the model's fit reaches the data-parallel fit, and that is the only way between the two
    assert "torchrl_coda.diffusion.distributed" in graph["torchrl_coda.diffusion.model"]
    assert "torchrl_coda.diffusion.model" not in graph["torchrl_coda.diffusion.distributed"]
    # the cycle detector finds a cycle through a TYPE_CHECKING import
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_imports_point_down_the_floors():
    graph = import_graph()
    assert set(ALLOWED) >= {floor(m) for m in graph}, "a new sub-package needs its floor in ALLOWED"
    wrong = sorted((m, t) for m, ts in graph.items() for t in ts
                   if floor(t) != floor(m) and floor(t) not in ALLOWED[floor(m)] and (m, t) not in SHIMS)
    assert wrong == []


def test_data_imports_no_env_training_or_replay_code_beyond_the_shims():
    graph = import_graph()
    reaching = sorted((m, t) for m, ts in graph.items() if floor(m) == "data" for t in ts
                      if floor(t) in ("envs", "train", "replay", "collectors"))
    assert set(reaching) == SHIMS  # and each shim still exists (remove it from SHIMS when it goes)
