"""The package's import layering, read from its own AST: a house whose arrows all point one way.

Every ``import`` counts, at module level, inside functions and under ``TYPE_CHECKING`` alike: a
cycle hidden in function scope is still a cycle for the reader. Packages may import only the
floors below them (:data:`ALLOWED`); the deprecated shims kept for one release are the only
exceptions, listed in :data:`SHIMS`, and no module imports a shim. Inside the top floor, ``train``,
each job has its room (:data:`TRAIN_ROOMS`), and the rooms do not import one another.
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
    ("torchrl_coda.data.collect", "torchrl_coda.train.dataset_generator.collect"),
    ("torchrl_coda.data.behaviour", "torchrl_coda.train.dataset_generator.behaviour"),
    ("torchrl_coda.data", "torchrl_coda.envs.polynomial"),  # make_polynomial_dataset, lazily
    # the train package's flat modules, moved into one sub-package per job
    ("torchrl_coda.train.collect", "torchrl_coda.train.dataset_generator.collect"),
    ("torchrl_coda.train.collect_config", "torchrl_coda.train.dataset_generator.config"),
    ("torchrl_coda.train.collect_env", "torchrl_coda.train.dataset_generator.env"),
    ("torchrl_coda.train.collect_datasets", "torchrl_coda.train.dataset_generator.record"),
    ("torchrl_coda.train.behaviour", "torchrl_coda.train.dataset_generator.behaviour"),
    ("torchrl_coda.train.mamujoco_config", "torchrl_coda.train.mamujoco.config"),
    ("torchrl_coda.train.mamujoco_diffusion", "torchrl_coda.train.mamujoco.diffusion"),
    ("torchrl_coda.train.mamujoco_env", "torchrl_coda.train.mamujoco.env"),
    ("torchrl_coda.train.sweep", "torchrl_coda.train.mamujoco.sweep"),
    ("torchrl_coda.train.sweep_ray", "torchrl_coda.train.mamujoco.sweep_ray"),
    ("torchrl_coda.train.summary", "torchrl_coda.train.mamujoco.summary"),
    ("torchrl_coda.train.summary_plots", "torchrl_coda.train.mamujoco.summary_plots"),
    ("torchrl_coda.train.summary_tables", "torchrl_coda.train.mamujoco.summary_tables"),
    ("torchrl_coda.train.paired", "torchrl_coda.train.mamujoco.paired"),
    ("torchrl_coda.train.diagnostics", "torchrl_coda.train.mamujoco.diagnostics"),
    ("torchrl_coda.train.polynomial_games", "torchrl_coda.train.polynomial.games"),
}
# the modules that are nothing but a deprecated re-export (``torchrl_coda.data`` is a real package)
SHIM_MODULES = {m for m, _ in SHIMS} - {"torchrl_coda.data"}
# the train package's rooms, one per job, and the rooms each may import (besides itself)
TRAIN_ROOMS = {
    "dataset_generator": set(),  # the MATD3 dataset generator
    "mamujoco": set(),  # the MaMuJoCo experiment
    "polynomial": set(),  # the polynomial-game experiment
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
    assert set(reaching) == {(m, t) for m, t in SHIMS if floor(m) == "data"}


def test_every_shim_exists_and_nothing_imports_one():
    graph = import_graph()
    assert [s for s in sorted(SHIMS) if s[1] not in graph.get(s[0], ())] == []  # remove it from SHIMS when it goes
    importing = sorted((m, t) for m, ts in graph.items() for t in ts if t in SHIM_MODULES)
    assert importing == []


def room(module: str) -> str | None:
    """The train sub-package (room) of ``module``, ``None`` outside them."""
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[1] == "train" and parts[2] in TRAIN_ROOMS else None


def test_the_train_package_is_one_room_per_job():
    graph = import_graph()
    flat = sorted(m for m in graph if floor(m) == "train" and room(m) is None
                  and m not in SHIM_MODULES and m != "torchrl_coda.train")
    assert flat == []  # new training code goes into a room (or a new one, added to TRAIN_ROOMS)
    assert {room(m) for m in graph} >= set(TRAIN_ROOMS)
    wrong = sorted((m, t) for m, ts in graph.items() for t in ts
                   if room(m) and room(t) and room(t) != room(m) and room(t) not in TRAIN_ROOMS[room(m)])
    assert wrong == []  # e.g. the dataset generator and the polynomial game never import the MaMuJoCo experiment
